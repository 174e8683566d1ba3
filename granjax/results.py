"""What the drivers return: ``Result`` (one parameter set) and ``SweepResult`` (a sweep)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .provenance import jsonable

__all__ = ["Result", "SweepResult", "RampResult", "MEASURES", "DATAFRAME_HINT"]

MEASURES = ("Q", "E", "H_b", "Gamma_b", "H_s", "Gamma_s")
"""The scalar flow measures of a ``Result`` (Eq. (8)), each with its ``<name>_err``."""

DATAFRAME_HINT = "pip install 'granjax[dataframe]'"
"""How to get pandas, the optional extra of ``to_dataframe``."""


def pandas():
    """The ``pandas`` module, or an ``ImportError`` saying how to install it (an optional
    extra: only ``to_dataframe`` needs it)."""
    try:
        import pandas as pd
    except ImportError as e:
        raise ImportError(f"to_dataframe needs pandas, an optional extra of granjax: "
                          f"{DATAFRAME_HINT} (or pip install pandas)") from e
    return pd


@dataclass(eq=False)
class Result(Mapping):
    """Statistics of one parameter set: a read-only mapping of the statistics (numpy arrays and
    Python numbers; angles in degrees), so ``res["H_b"]``, ``"H_b" in res``, ``dict(res)`` and
    ``res.keys()`` work; ``res.to_json()`` is the CLI's object, ``res.to_dataframe()`` one
    row of a ``pandas.DataFrame``. Two results compare equal only when they are the same
    object (the statistics hold arrays).

    Attributes:
        params: the parameters used (``N``, ``phi``, ``phi_s`` in degrees, ``rho``, ``J``).
        run: the run's settings as used (``granjax.drivers.run_echo``), with ``dtype``, the
            precision (``"float64"`` or ``"float32"``).
        stats: ``v_mean`` (N,) mean velocity per layer, bottom first, (g d)^1/2; ``Q``, ``E``,
            ``H_b``, ``Gamma_b``, ``H_s``, ``Gamma_s`` (Eq. (8) of the paper; depths in grain
            diameters, shear rates per (d/g)^1/2), each with ``*_err`` (standard error over
            batch means and replicas), ``error_source``.
        raw: the per-replica arrays of the driver (marks, hop counts, energies, counters,
            end states), leading axis the replicas.
        wall_s, compile_s: integration and compilation time, seconds.
        dtype: (property) the precision the run used, ``"float64"`` or ``"float32"``.
    """

    params: dict
    run: dict
    stats: dict
    raw: dict = field(repr=False)
    wall_s: float = 0.0
    compile_s: float = 0.0

    def __getitem__(self, k):
        return self.stats[k]

    def __iter__(self):
        return iter(self.stats)

    def __len__(self):
        return len(self.stats)

    __eq__ = object.__eq__  # not Mapping's: comparing arrays has no single truth value
    __hash__ = object.__hash__

    @property
    def dtype(self) -> str:
        """The precision of the run's arithmetic: ``"float64"`` or ``"float32"`` (recorded by
        the driver in ``run``; else read from the raw arrays)."""
        if self.run.get("dtype") is not None:
            return str(self.run["dtype"])
        marks = self.raw.get("marks") if self.raw else None
        return str(np.asarray(marks).dtype) if marks is not None else None

    def row(self) -> dict:
        """The scalars of this result as one flat dict: the parameters (``N``, ``phi``,
        ``phi_s`` in degrees, ``rho``, ``J``), each flow measure and its ``<name>_err``,
        ``error_source``, the run's settings (``dt``, durations, ``method``, ...), ``dtype``,
        ``wall_s`` and ``compile_s``. NaN stays NaN (no estimate)."""
        out = {k: v for k, v in self.params.items()}
        for k in MEASURES:
            out[k] = float(self.stats[k])
            out[k + "_err"] = float(self.stats[k + "_err"])
        out["error_source"] = self.stats.get("error_source")
        out.update({k: v for k, v in self.run.items() if k not in out and np.ndim(v) == 0})
        out.update(dtype=self.dtype, wall_s=self.wall_s, compile_s=self.compile_s)
        return out

    def to_dataframe(self):
        """A one-row ``pandas.DataFrame`` of ``row()`` (pandas is an optional extra:
        ``pip install 'granjax[dataframe]'``)."""
        return pandas().DataFrame([self.row()])

    def to_json(self) -> dict:
        """The CLI's JSON object (lists and floats; NaN as None); ``dtype`` records the
        precision."""
        s = self.stats
        out = {k: jsonable(s[k]) for k in ("v_mean", "v_mean_err", "Q", "E", "H_b", "H_b_err",
                                        "Gamma_b", "Gamma_b_err", "H_s", "H_s_err", "Gamma_s",
                                        "Gamma_s_err", "Q_err", "E_err")}
        raw = self.raw
        out.update(
            hops=jsonable(np.sum(raw["k1"] - raw["k0"], axis=0).astype(int)),
            energy_start=jsonable(np.sum(raw["energy_start"])),
            energy_end=jsonable(np.sum(raw["energy_end"])),
            dissipated=jsonable(np.sum(raw["dissipated"])),
            max_energy_rise=jsonable(np.sum(np.maximum(raw["max_energy_rise"], 0.0))),
            steps=int(np.max(raw["steps"])),
            sub_steps=int(np.sum(raw["n_iter"])),
            crossings=int(np.sum(raw["n_hops"])),
            catches=int(np.sum(raw["n_catches"])),
            slips=int(np.sum(raw["n_slips"])),
            error_source=s["error_source"],
            wall_s=self.wall_s, compile_s=self.compile_s, dtype=self.dtype)
        out.update({k: jsonable(v) for k, v in self.params.items()})
        out.update({k: jsonable(v) for k, v in self.run.items()})
        return out


class SweepResult(NamedTuple):
    """The results of a sweep: one ``Result`` per angle, and the times of the one compiled
    batch. A named tuple, so ``results, wall_s, compile_s = granjax.sweep(...)`` keeps working;
    ``to_dataframe()`` gives one row per angle, ``to_json()`` the CLI's objects.

    Attributes:
        results: list of ``Result``, in the order of the angles given.
        wall_s: integration time of the whole batch, seconds.
        compile_s: compilation time, seconds.
    """

    results: list
    wall_s: float
    compile_s: float

    def to_json(self) -> list:
        """The CLI's JSON objects, one per angle (``Result.to_json``)."""
        return [r.to_json() for r in self.results]

    def to_dataframe(self):
        """A ``pandas.DataFrame`` with one row per angle, in the order of the sweep: the
        columns of ``Result.row`` (the parameters, every flow measure with its ``_err``, the
        run's settings, ``dtype``). pandas is an optional extra:
        ``pip install 'granjax[dataframe]'``."""
        return pandas().DataFrame([r.row() for r in self.results])


class RampResult(dict):
    """The windows of an angle ramp (``granjax.ramp.ramp``): a dict of numpy arrays, one entry
    per window along the first axis.

    Keys:
        phi_deg: (W,) mean angle of each window, degrees. t: (W,) window midpoint, time units
            since the ramp started. v: (W, N) window-mean velocity profile, (g d)^1/2.
        H_b, Gamma_b, H_s, Gamma_s, Q, E: (W,) Eq. (8) of each window's profile.
        hops: (W, N) net forward hops per layer; held_frac: (W, N) fraction of chunks held;
        ke: (W,) summed kinetic energy samples.
        theta_end, omega_end, held_end: (N,) the last window's end state.
        rate (rad per time unit, signed), window, t_prepare (time units), wall_s (seconds).
    """

    def to_json(self) -> dict:
        """JSON-safe copy (lists, None for non-finite numbers)."""
        return jsonable(dict(self))
