"""Studies of the chaotic pile's sensitivities: ``sensitivity_chaos`` (windowed tangents
against finite differences), ``nilss`` (least-squares shadowing), ``fdt_response``
(fluctuation-dissipation response)."""
