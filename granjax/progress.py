"""Progress on stderr, shared by every long-running driver: a bar (``tqdm.auto``: a text bar on
a terminal, a widget in Jupyter where ipywidgets is installed) and a notice while JAX compiles.

Nothing here ever writes to stdout (the CLI's ``--json`` output stays one JSON object).
"""

from __future__ import annotations

import sys
import threading
import time
import warnings

with warnings.catch_warnings():  # Jupyter without ipywidgets: tqdm.auto falls back to the text
    warnings.simplefilter("ignore")  # bar and says so on import; the text bar is fine here
    from tqdm.auto import tqdm

__all__ = ["Progress", "Compiling", "COMPILE_NOTICE_DELAY_S"]

COMPILE_NOTICE_DELAY_S = 0.5
"""A compilation shorter than this (seconds; e.g. one found in JAX's cache) shows no notice."""


class Progress:
    """Progress of ``total`` units of work, drawn on stderr when ``enabled`` (``tqdm.auto``).

    Args:
        total: units of work (grid steps, say); at least 1 is assumed.
        label: text in front of the bar.
        enabled: draw the bar (False: count silently).

    Attributes:
        done: units recorded so far; total, label, enabled: as given.
    """

    def __init__(self, total: int, label: str, enabled: bool):
        self.total, self.label, self.enabled = max(int(total), 1), label, bool(enabled)
        self.done, self.t0 = 0, time.perf_counter()
        self.bar = tqdm(total=self.total, desc=str(label), disable=not self.enabled,
                        file=sys.stderr, unit="step", unit_scale=True, dynamic_ncols=True,
                        leave=True, smoothing=0.1)

    def update(self, n: int):
        """Record ``n`` more units done and redraw (tqdm redraws at most every 0.1 s)."""
        self.done += n
        if self.enabled:
            self.bar.update(n)

    def close(self):
        """End the bar (its line is left on the terminal)."""
        self.bar.close()


class Compiling:
    """A context manager around a compilation: when ``enabled`` and it lasts longer than
    ``delay`` seconds, ``"{label}: compiling..."`` appears on stderr as soon as that delay has
    passed, and ``" done (12.3 s)"`` ends the line when it returns (a compilation found in the
    cache shows nothing). The notice is written from a timer thread while the main thread
    waits for XLA.

    Args:
        label: the run's name (``"simulate"``, ``"sweep"``).
        enabled: show the notice at all (the drivers: progress asked for, or stderr a terminal).
        delay: seconds before the notice appears (``COMPILE_NOTICE_DELAY_S``).
    """

    def __init__(self, label: str, enabled: bool, delay: float = COMPILE_NOTICE_DELAY_S):
        self.label, self.enabled, self.delay = str(label).rstrip(), bool(enabled), delay
        self.shown, self.lock, self.timer, self.t0 = False, threading.Lock(), None, 0.0

    def show(self):
        with self.lock:
            if self.timer is None or self.shown:  # already finished, or shown
                return
            self.shown = True
            sys.stderr.write(f"{self.label}: compiling...")
            sys.stderr.flush()

    def __enter__(self):
        self.t0 = time.perf_counter()
        if self.enabled:
            self.timer = threading.Timer(self.delay, self.show)
            self.timer.daemon = True
            self.timer.start()
        return self

    def __exit__(self, exc_type, exc, tb):
        if self.timer is None:
            return False
        with self.lock:
            self.timer.cancel()
            self.timer = None
            if self.shown:
                end = f" done ({time.perf_counter() - self.t0:.1f} s)" if exc_type is None else ""
                sys.stderr.write(end + "\n")
                sys.stderr.flush()
        return False
