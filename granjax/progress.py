"""A minimal progress bar on stderr (no dependency), shared by every long-running driver."""

from __future__ import annotations

import sys
import time

__all__ = ["Progress"]


class Progress:
    """Progress of ``total`` units of work, drawn on stderr when ``enabled``.

    Args:
        total: units of work (grid steps, say); at least 1 is assumed.
        label: text in front of the bar.
        enabled: draw the bar (False: count silently).
    """

    def __init__(self, total: int, label: str, enabled: bool):
        self.total, self.label, self.enabled = max(total, 1), label, enabled
        self.done, self.t0 = 0, time.perf_counter()

    def update(self, n: int):
        """Record ``n`` more units done and redraw."""
        self.done += n
        if not self.enabled:
            return
        frac = min(self.done / self.total, 1.0)
        el = time.perf_counter() - self.t0
        eta = el / frac - el if frac > 0 else float("nan")
        bar = "#" * int(30 * frac)
        sys.stderr.write(f"\r{self.label} [{bar:<30}] {100 * frac:5.1f}%  {el:6.1f}s elapsed, "
                         f"~{eta:6.1f}s left")
        sys.stderr.flush()

    def close(self):
        """End the bar's line."""
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()
