"""``python -m granjax.full ...``: one run of the full model, its JSON on stdout
(``granjax.full.runs.main``)."""

import sys

from .runs import main

if __name__ == "__main__":
    sys.exit(main())
