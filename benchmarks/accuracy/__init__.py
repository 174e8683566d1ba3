"""Accuracy: ``orbit`` (one grain against its exact orbit; the check shared with the tests),
``workprec`` (work-precision diagrams), ``dtconv`` (H_b against dt), ``catch_sensitivity``
(the catch tolerances), ``stress`` (the stress table), ``lyapunov`` (the largest exponent)."""
