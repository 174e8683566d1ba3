"""Reproduce the figures and stated numbers of Andreotti & Douady (PRE 63, 031305, 2001).

``granjax reproduce [--quick] [--only FIG,...] --out DIR`` runs the *stages* the chosen
figures need (each a set of steady runs or ramps), then writes, for every figure X,

    DIR/X/X.png       the picture (matplotlib; labelled axes with units, legends)
    DIR/X/data.npz    every array it was drawn from
    DIR/X/data.csv    the plotted points as a flat table
    DIR/X/meta.json   parameters, seeds, dt, durations, ramp rates, package versions, git
                      revision, wall times, and the figure's key numbers

and ``DIR/comparison.md`` (the paper's numbers beside ours) and ``DIR/summary.json``.
``granjax plot DIR/X`` redraws a figure from its data alone (no simulation).

Every number comes from the accurate default integrator (``stickslip``) in float64. Steady
points run one pile at a time (``granjax.ramp.steady_point``; see that module for why not
vmapped), ramps through ``granjax.ramp.ramp`` (phi' in **rad** per time unit, as in the
paper's Sec. III C).

Modes: ``--quick`` (small N where the figure allows, short averages, coarse angle steps, fast
ramps: a smoke test of the whole pipeline, a few minutes on 2 cores; its numbers are not the
paper's statistics) and the full mode (the paper's statistics: >= 1000 time units per point
after a transient of 2000, replicas for error bars, ramps at the paper's 1e-5 rad per time
unit; hours: ``--estimate`` prints the plan and an estimate without running).

Angles in degrees at the edge, times in (d/g)^1/2, velocities in (g d)^1/2.
"""

from __future__ import annotations

import csv
import datetime as _dt
import json
import math
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..provenance import git_revision, jsonable, versions

__all__ = ["FIGURES", "config", "Reproduction", "write_figure", "load_figure", "redraw",
           "parse_only", "estimate", "classify_top", "moving_block", "STATES"]

FIGURES = ("fig3", "fig4", "fig5", "fig6", "fig7", "fig8", "fig9", "fig10", "fig11",
           "hysteresis", "metastable", "full_compare")

TITLES = {
    "fig3": "Fig. 3: the pile at 24 deg (one chain, moving layers marked) and its mean velocity profile",
    "fig4": "Fig. 4: mean velocity profiles, 16 to 35 deg",
    "fig5": "Fig. 5: velocity gradients Gamma_s, Gamma_b along the ramps, and one grain's velocity",
    "fig6": "Fig. 6: flow depths H_b, H_s along the ramps, and the trap-depth estimate",
    "fig7": "Fig. 7: flow depth H_b for N = 10 to 50",
    "fig8": "Fig. 8: flow depth H_b for rho = 1 and 2",
    "fig9": "Fig. 9: flow depth H_b for phi_s = 35 to 50 deg, with the fit alpha sin(phi)/sin(phi_c - phi)",
    "fig10": "Fig. 10: flow depth H_b for J = 0.25 to 1, with the fit alpha sin(phi)/sin(phi_c - phi)",
    "fig11": "Fig. 11: trapping model vs the no-trap averaged model, viscous and Bagnold shapes",
    "hysteresis": "Sec. III C: hysteresis (decreasing, increasing ramps; start from rest)",
    "metastable": "Footnote [9]: relaxation below ~6.5 deg and the metastable states up to 16 deg",
    "full_compare": "Full model (Eqs. 3-6) vs Eq. (7): one grain, then H_b, phi_d, phi_c and profiles "
                    "along the same descending staircase",
}

# Parameter sets of Figs. 8-10 (reference: rho = 1, phi_s = 40 deg, J = 0.5), with the angle
# range (deg) that covers each one's flowing range and divergence.
SETS = {
    "ref": (dict(), (14, 40)),
    "rho2": (dict(rho=2.0), (16, 42)),
    "phis35": (dict(phi_s=35.0), (12, 36)),
    "phis45": (dict(phi_s=45.0), (16, 46)),
    "phis50": (dict(phi_s=50.0), (18, 50)),
    "J0.25": (dict(J=0.25), (14, 42)),
    "J0.75": (dict(J=0.75), (12, 38)),
    "J1": (dict(J=1.0), (12, 38)),
}
FIG_SETS = {"fig8": ("ref", "rho2"), "fig9": ("phis35", "ref", "phis45", "phis50"),
            "fig10": ("J0.25", "ref", "J0.75", "J1")}

STATES = ("all at rest", "last layer only", "last but one only", "two last layers",
          "deeper flow")
"""Footnote [9]'s states, by which layers hop relative to the one beneath in a window."""


def _grid(lo, hi, step):
    return np.round(np.arange(lo, hi + 1e-9, step), 10)


def config(quick: bool, dt: float = 0.01, seed: int = 0) -> dict:
    """The settings of every stage (angles in degrees, times in time units, rates in rad per
    time unit). Quick: a smoke test of the pipeline; full: the paper's statistics."""
    if quick:
        return dict(
            mode="quick", dt=dt, seed=seed,
            snapshot=dict(N=50, phi=24.0, t_transient=200, t_average=300, replicas=1, batches=6),
            profiles=dict(N=50, phis=_grid(16, 34, 3), t_transient=100, t_average=200,
                          replicas=1, batches=4),
            ramps=dict(N=20, rate=2e-4, window=50, t_prepare=200, hi=35.0, lo=16.0),
            rest=dict(N=20, phi_from=36.0, phi_to=42.0, rate=2e-4, window=20),
            depth_N=dict(Ns=(10, 20, 30), phis=_grid(16, 34, 3), t_transient=100,
                         t_average=200, replicas=1, batches=4),
            sets=dict(N=20, step=2.0, t_transient=100, t_average=200, replicas=1, batches=4),
            metastable=dict(N=20, phis=_grid(2, 16, 2), t_transient=100, t_average=100,
                            replicas=4, batches=2, ramp_from=16.0, ramp_to=2.0, rate=2e-4,
                            window=20, t_prepare=200),
            full_compare=_full_compare_cfg(True),
        )
    return dict(
        mode="full", dt=dt, seed=seed,
        snapshot=dict(N=50, phi=24.0, t_transient=2000, t_average=2000, replicas=4, batches=10),
        profiles=dict(N=50, phis=_grid(16, 35, 0.5), t_transient=2000, t_average=1000,
                      replicas=2, batches=10),
        ramps=dict(N=50, rate=1e-5, window=1000, t_prepare=1000, hi=35.0, lo=16.0),
        rest=dict(N=50, phi_from=30.0, phi_to=41.0, rate=1e-5, window=500),
        depth_N=dict(Ns=(10, 20, 30, 40), phis=_grid(16, 35, 1), t_transient=2000,
                     t_average=1000, replicas=2, batches=10),
        sets=dict(N=50, step=1.0, t_transient=2000, t_average=1000, replicas=2, batches=10),
        metastable=dict(N=50, phis=_grid(2, 16, 1), t_transient=1000, t_average=1000,
                        replicas=8, batches=4, ramp_from=16.0, ramp_to=2.0, rate=1e-5,
                        window=500, t_prepare=1000),
        full_compare=_full_compare_cfg(False),
    )


def _full_compare_cfg(quick: bool) -> dict:
    """The ``full_compare`` stage: ``granjax.compare_full.plan`` (quick: N = 10, five angles,
    2 replicas, 30 + 30 time units; full: N = 10, 20, 50)."""
    from ..full.compare import plan
    return plan(quick)


# Wall seconds per pile time unit of the full model along the staircases of
# ``python -m granjax.compare_full`` (one pile at a time, dt = 0.01, compile included; shared
# 2-core box at load average 6-10, 2026-12-13: 238 s / 14400, 405 s / 8100, 415 s / 800 pile
# time units for N = 10, 20, 50; docs/full_model.md sections 5 and 7). Used by --estimate only.
FULL_COST_S_PER_TU = {10: 1.65e-2, 20: 5.0e-2, 50: 0.52}


# Wall seconds per simulated time unit of one pile (stickslip, dt = 0.01, one pile at a time,
# compile excluded), measured on the project's 2-core box (2026-12-13, commit 8317768,
# `granjax.simulate` at 24 deg, 100 + 200 time units; noisy: load average ~3.5 from other
# jobs). Used by --estimate only.
COST_S_PER_TU = {10: 2.8e-4, 20: 5.0e-4, 30: 7.4e-4, 40: 1.05e-3, 50: 1.53e-3}
COMPILE_S = 7.0


def _full_cost(N: int) -> float:
    """Wall seconds per time unit of one full-model pile (interpolated in log)."""
    Ns = sorted(FULL_COST_S_PER_TU)
    return float(np.exp(np.interp(N, Ns, np.log([FULL_COST_S_PER_TU[n] for n in Ns]))))


def _cost(N: int) -> float:
    if N in COST_S_PER_TU:
        return COST_S_PER_TU[N]
    Ns = sorted(COST_S_PER_TU)
    return float(np.exp(np.interp(N, Ns, np.log([COST_S_PER_TU[n] for n in Ns]))))


def parse_only(text: str | None) -> tuple[str, ...]:
    """``--only`` value: comma-separated figure names (``fig5``, ``5`` or ``Fig5``). Raises
    ValueError naming --only for an unknown name."""
    if text is None:
        return FIGURES
    out = []
    for part in text.split(","):
        p = part.strip().lower()
        if not p:
            continue
        if p.isdigit():
            p = "fig" + p
        if p not in FIGURES:
            raise ValueError(f"only = {part.strip()!r} is not a figure; choose from "
                             f"{', '.join(FIGURES)} (--only)")
        if p not in out:
            out.append(p)
    if not out:
        raise ValueError("only = '' names no figure (--only)")
    return tuple(out)


def _stages_for(figs) -> list:
    need = []

    def add(s):
        if s not in need:
            need.append(s)
    for f in figs:
        if f in ("fig3", "fig11"):
            add("snapshot")
        if f == "fig4":
            add("profiles")
        if f == "fig7":
            add("profiles")
            add("depth_N")
        if f in ("fig5", "fig6"):
            add("ramps")
        if f == "hysteresis":
            add("ramps")
            add("rest")
        if f in FIG_SETS:
            for s in FIG_SETS[f]:
                add(("set", s))
        if f == "metastable":
            add("metastable")
        if f == "full_compare":
            add("full_compare")
    return need


def _set_phis(cfg, name):
    lo, hi = SETS[name][1]
    return _grid(lo, hi, cfg["sets"]["step"])


def _plan(cfg, stage):
    """(list of (N, pile time units) pieces, description) for a stage."""
    if stage == "snapshot":
        s = cfg["snapshot"]
        return [(s["N"], s["replicas"] * (s["t_transient"] + s["t_average"]))], \
            f"N = {s['N']}, phi = {s['phi']:g} deg, {s['replicas']} replicas"
    if stage == "profiles":
        s = cfg["profiles"]
        return [(s["N"], len(s["phis"]) * s["replicas"] * (s["t_transient"] + s["t_average"]))], \
            f"N = {s['N']}, {len(s['phis'])} angles, {s['replicas']} replicas"
    if stage == "depth_N":
        s = cfg["depth_N"]
        return [(N, len(s["phis"]) * s["replicas"] * (s["t_transient"] + s["t_average"]))
                for N in s["Ns"]], f"N = {s['Ns']}, {len(s['phis'])} angles each"
    if stage == "ramps":
        s = cfg["ramps"]
        T = math.radians(s["hi"] - s["lo"]) / s["rate"] + s["t_prepare"]
        return [(s["N"], 2 * T)], f"N = {s['N']}, two ramps of {T:.0f} time units"
    if stage == "rest":
        s = cfg["rest"]
        T = math.radians(s["phi_to"] - s["phi_from"]) / s["rate"]
        return [(s["N"], T)], f"N = {s['N']}, {T:.0f} time units from rest"
    if stage == "metastable":
        s = cfg["metastable"]
        T = math.radians(s["ramp_from"] - s["ramp_to"]) / s["rate"] + s["t_prepare"]
        return [(s["N"], len(s["phis"]) * s["replicas"] * (s["t_transient"] + s["t_average"]) + T)], \
            f"N = {s['N']}, {len(s['phis'])} angles x {s['replicas']} replicas, one ramp"
    if stage == "full_compare":  # full-model time units in Eq. (7)-equivalent units (x cost ratio)
        pieces = []
        for N, s in cfg["full_compare"]["piles"].items():
            tu = len(s["phis"]) * s["replicas"] * (s["t_transient"] + s["t_average"])
            full_tu = tu * _full_cost(int(N)) / _cost(int(N))
            pieces.append((int(N), 2 * tu + full_tu))
        return pieces, (f"full model vs Eq. (7), N = {', '.join(str(n) for n in cfg['full_compare']['piles'])}"
                        ", descending staircases")
    if isinstance(stage, tuple):
        s = cfg["sets"]
        n = len(_set_phis(cfg, stage[1]))
        return [(s["N"], n * s["replicas"] * (s["t_transient"] + s["t_average"]))], \
            f"set {stage[1]}: N = {s['N']}, {n} angles"
    raise KeyError(stage)


def _stage_name(stage) -> str:
    return stage if isinstance(stage, str) else f"set_{stage[1]}"


def estimate(cfg, figs) -> list[dict]:
    """Planned stages: pile time units and estimated wall seconds (``COST_S_PER_TU``)."""
    rows = []
    for st in _stages_for(figs):
        pieces, desc = _plan(cfg, st)
        tu = sum(t for _, t in pieces)
        sec = sum(t * _cost(N) for N, t in pieces)
        rows.append(dict(stage=_stage_name(st), description=desc, pile_time_units=tu,
                         estimate_s=sec))
    return rows


# ------------------------------------------------------------------------ provenance



# ------------------------------------------------------------------------ classification

def moving_block(held) -> np.ndarray:
    """Number of contiguous free (moving) layers from the free surface down, per snapshot
    (held: (..., N) bool)."""
    held = np.asarray(held, bool)
    rev = held[..., ::-1]
    first = np.where(rev.any(-1), np.argmax(rev, -1), held.shape[-1])
    return first


def classify_top(hops) -> np.ndarray:
    """Footnote [9]'s state index (see ``STATES``) of each window from its net hops (..., N):
    which layers kept moving relative to the one beneath (>= 2 net hops in the window: a
    single hop is a relaxing layer falling into the next trap)."""
    moved = np.abs(np.asarray(hops)) >= 2
    N = moved.shape[-1]
    last = moved[..., -1]
    second = moved[..., -2] if N > 1 else np.zeros_like(last)
    deeper = moved[..., :-2].any(-1) if N > 2 else np.zeros_like(last)
    state = np.where(deeper, 4, np.where(last & second, 3, np.where(second, 2,
                                                                    np.where(last, 1, 0))))
    return state


def n_moving(hops) -> np.ndarray:
    """Layers that kept moving relative to the one beneath in a window (>= 2 net hops), per
    window: (..., N) -> (...)."""
    return (np.abs(np.asarray(hops)) >= 2).sum(-1)


# ------------------------------------------------------------------------ the stages

@dataclass
class _Ctx:
    cfg: dict
    progress: bool
    out: Path
    resume: bool


class Reproduction:
    """Runs the stages (memoised) and writes the figures."""

    def __init__(self, cfg: dict, out, *, progress: bool = True, resume: bool = False,
                 log=None):
        self.cfg, self.out, self.progress, self.resume = cfg, Path(out), progress, resume
        self.cache: dict = {}
        self.walls: dict = {}
        self.log = log or sys.stderr

    # -- helpers
    def _run(self, **kw):
        from ..params import RunSpec
        c = self.cfg
        return RunSpec(dt=c["dt"], seed=c["seed"], **kw)

    def _params(self, N, phi, **over):
        from ..params import Params
        base = dict(N=N, phi=phi, phi_s=40.0, rho=1.0, J=0.5)
        base.update(over)
        return Params.from_degrees(**base)

    def _bar(self, stage, total_steps):
        from ..progress import Progress
        return Progress(total_steps, f"{_stage_name(stage):<12}", self.progress)

    def _sweep(self, stage, N, phis, s, over=None, protocol="descending"):
        """Steady points at the angles ``phis`` (one pile at a time). ``descending``: each
        replica starts randomly at the largest angle and every lower angle continues from the
        end of the previous one (a staircase ramp: the deep layers, set moving by a random
        start, need thousands of time units to stop at low angles otherwise); ``random``: a
        fresh random start at every angle."""
        from ..ramp import steady_point
        run = self._run(t_transient=s["t_transient"], t_average=s["t_average"],
                        replicas=s["replicas"], batches=s["batches"])
        for phi in phis:
            run.check_stable(self._params(N, float(phi), **(over or {})))
        steps = len(phis) * s["replicas"] * (run.n_steps(s["t_transient"]) + run.n_steps(s["t_average"]))
        bar = self._bar(stage, steps)
        order = sorted(phis, reverse=True) if protocol == "descending" else list(phis)
        # One checkpoint per sweep, rewritten (atomically) after every angle: a crash or
        # Ctrl-C loses at most the angle in progress; --resume reloads the finished angles and
        # the staircase's end states and continues to the numbers of an uninterrupted run.
        ck = self._ckpt(f"sweep_{_stage_name(stage)}_N{N}")
        first = self._params(N, float(order[0]), **(over or {}))
        settings = dict(stage=_stage_name(stage), N=N, phis=[float(x) for x in order],
                        over=over or {}, protocol=protocol, run=_run_echo(run),
                        base=_params_echo(first))
        pts, carries = {}, None
        if self.resume and ck.exists():
            pts, carries = _load_points(ck, settings, first, run)
            bar.update(len(pts) * steps // len(phis))
            if pts:
                self.log.write(f"  {_stage_name(stage)} N={N}: resumed {len(pts)} of {len(phis)} angles from {ck}\n")
        if protocol != "descending":
            carries = None
        try:
            for phi in order:
                if float(phi) in pts:
                    continue
                pt = steady_point(self._params(N, float(phi), **(over or {})), run, bar, carries)
                if protocol == "descending":
                    carries = pt["carries"]
                pts[float(phi)] = pt
                _save_points(ck, [pts[float(x)] for x in order if float(x) in pts], settings)
        finally:
            bar.close()
        pts = [pts[float(p)] for p in phis]
        keys = ("H_b", "H_b_err", "H_s", "H_s_err", "Gamma_b", "Gamma_b_err", "Gamma_s",
                "Gamma_s_err", "Q", "E")
        res = {k: np.array([p[k] for p in pts], float) for k in keys}
        res["phis"] = np.asarray(phis, float)
        res["v"] = np.stack([p["v_mean"] for p in pts])
        res["v_err"] = np.stack([p["v_mean_err"] for p in pts])
        res["hops_last"] = np.stack([p["hops_batches"][:, -1] for p in pts])  # (A, R, N)
        res["held_snap"] = np.stack([p["held_snap"] for p in pts])
        res["run"] = _run_echo(run) | dict(protocol=protocol)
        res["N"] = N
        res["_points"] = pts
        return res

    def stage(self, st):
        if st in self.cache:
            return self.cache[st]
        t0 = time.perf_counter()
        fn = {"snapshot": self._snapshot, "profiles": self._profiles, "depth_N": self._depth_N,
              "ramps": self._ramps, "rest": self._rest, "metastable": self._metastable,
              "full_compare": self._full_compare}
        res = fn[st]() if isinstance(st, str) else self._set(st[1])
        self.walls[_stage_name(st)] = time.perf_counter() - t0
        self.cache[st] = res
        return res

    def _snapshot(self):
        from ..ramp import steady_point
        s = self.cfg["snapshot"]
        p = self._params(s["N"], s["phi"])
        run = self._run(t_transient=s["t_transient"], t_average=s["t_average"],
                        replicas=s["replicas"], batches=s["batches"])
        run.check_stable(p)
        bar = self._bar("snapshot", s["replicas"] * (run.n_steps(s["t_transient"]) + run.n_steps(s["t_average"])))
        try:
            pt = steady_point(p, run, bar)
        finally:
            bar.close()
        pt["run"] = _run_echo(run)
        return pt

    def _profiles(self):
        s = self.cfg["profiles"]
        return self._sweep("profiles", s["N"], s["phis"], s)

    def _depth_N(self):
        s = self.cfg["depth_N"]
        return {N: self._sweep("depth_N", N, s["phis"], s) for N in s["Ns"]}

    def _set(self, name):
        s = self.cfg["sets"]
        return self._sweep(("set", name), s["N"], _set_phis(self.cfg, name), s, SETS[name][0])

    def _ckpt(self, name):
        d = self.out / ".state"
        d.mkdir(parents=True, exist_ok=True)
        return d / f"{name}.npz"

    def _ramp(self, label, N, start, **kw):
        from ..ramp import ramp
        run = self._run(start=start)
        return ramp(self._params(N, kw["phi_from_deg"]), run, checkpoint=self._ckpt(label),
                    resume=self.resume, progress=self.progress, label=f"{label:<12}", **kw) | \
            dict(run=_run_echo(run))

    def _ramps(self):
        s = self.cfg["ramps"]
        common = dict(rate=s["rate"], window=s["window"], t_prepare=s["t_prepare"])
        down = self._ramp("ramp_down", s["N"], "random", phi_from_deg=s["hi"], phi_to_deg=s["lo"], **common)
        up = self._ramp("ramp_up", s["N"], "random", phi_from_deg=s["lo"], phi_to_deg=s["hi"], **common)
        return dict(down=down, up=up, N=s["N"])

    def _rest(self):
        s = self.cfg["rest"]
        return self._ramp("ramp_rest", s["N"], "rest", phi_from_deg=s["phi_from"],
                          phi_to_deg=s["phi_to"], rate=s["rate"], window=s["window"], t_prepare=0.0)

    def _full_compare(self):
        """Both models along the same descending staircase (``granjax.compare_full``)."""
        from ..full.compare import figure_data
        s = self.cfg["full_compare"]
        steps = sum(len(p["phis"]) * p["replicas"] * 3 * round((p["t_transient"] + p["t_average"]) / self.cfg["dt"])
                    for p in s["piles"].values())
        bar = self._bar("full_compare", steps)
        try:
            arrays, table, nums = figure_data(dict(s, dt=self.cfg["dt"]), seed=self.cfg["seed"],
                                              bar=bar, checkpoint=self.out / ".state",
                                              resume=self.resume)
        finally:
            bar.close()
        return dict(arrays=arrays, table=table, numbers=nums)

    def _metastable(self):
        s = self.cfg["metastable"]
        pts = self._sweep("metastable", s["N"], s["phis"], s, protocol="random")
        ramp = self._ramp("ramp_low", s["N"], "random", phi_from_deg=s["ramp_from"],
                          phi_to_deg=s["ramp_to"], rate=s["rate"], window=s["window"],
                          t_prepare=s["t_prepare"])
        return dict(points=pts, ramp=ramp)


def _params_echo(p) -> dict:
    return dict(N=p.N, phi_s=float(p.phi_s), rho=float(p.rho), J=float(p.J))


_SEP = "__"  # entry names in a points checkpoint: p{i}__{key}[__{sub}]


def _save_points(path, pts: list, settings: dict) -> None:
    """Checkpoint the finished angles of a steady sweep (``ramp.steady_point`` dicts, in
    sweep order), their replicas' end states included, atomically (``checkpoint.save``)."""
    from .. import checkpoint

    arrays = {}
    for i, pt in enumerate(pts):
        for k, v in pt.items():
            name = f"p{i}{_SEP}{k}"
            if k == "carries":
                for r, c in enumerate(v):
                    arrays.update(checkpoint.tree_arrays(c, prefix=f"{name}{_SEP}{r}{_SEP}"))
            elif isinstance(v, dict):
                arrays.update({f"{name}{_SEP}{kk}": np.asarray(vv) for kk, vv in v.items()})
            else:
                arrays[name] = np.asarray(v)
    checkpoint.save(path, arrays, settings, n_points=len(pts))


def _load_points(path, settings: dict, params, run) -> tuple[dict, list | None]:
    """The finished angles of a checkpointed sweep (``{phi: point}``) and the end states of
    the last one's replicas; ``CheckpointError`` when the file is corrupted or belongs to
    another sweep (nothing is written)."""
    import jax.numpy as jnp
    import jax
    from .. import checkpoint
    from ..ramp import start

    f = checkpoint.load(path, settings, required=("n_points",))
    template = start(params, run, 0)
    pts, carries = {}, None
    for i in range(int(f["n_points"])):
        head = f"p{i}{_SEP}"
        pt: dict = {}
        for name, v in f.items():
            if not name.startswith(head):
                continue
            key, *sub = name[len(head):].split(_SEP, 1)
            if key == "carries":
                continue
            if sub:
                pt.setdefault(key, {})[sub[0]] = v
            elif v.ndim == 0:
                pt[key] = str(v) if v.dtype.kind == "U" else v.item()
            else:
                pt[key] = v
        carries = []
        for r in range(run.replicas):
            c = checkpoint.tree_from_arrays(f, template, prefix=f"{head}carries{_SEP}{r}{_SEP}", path=path)
            carries.append(jax.tree_util.tree_map(jnp.asarray, c))
        pt["carries"] = carries
        phi = settings["phis"][i]
        pts[float(phi)] = pt
    return pts, carries


def _run_echo(run) -> dict:
    from ..drivers import _run_echo as echo
    d = echo(run)
    d["chunk"] = run.chunk
    return d


# ------------------------------------------------------------------------ figures: data

def _one_grain(phis_deg, phi_s=40.0, rho=1.0, J=0.5):
    from .. import exact
    v = np.asarray(exact.one_grain_mean_velocity(np.radians(phis_deg), math.radians(phi_s), rho, J))
    return v


def _sweep_table(prefix, r):
    return {f"{prefix}phi_deg": r["phis"], f"{prefix}H_b": r["H_b"], f"{prefix}H_b_err": r["H_b_err"],
            f"{prefix}H_s": r["H_s"], f"{prefix}Gamma_b": r["Gamma_b"], f"{prefix}Gamma_s": r["Gamma_s"]}


def _flowing(r, min_layers=3):
    """Per angle: did the flow survive (more than 2 layers hopping in the last batch, in at
    least half of the replicas)?"""
    nm = n_moving(r["hops_last"])  # (A, R)
    return (nm >= min_layers).mean(-1) >= 0.5


def _phi_d(r):
    """Lowest angle from which the flow survives at every larger angle of the grid."""
    f = _flowing(r)
    if not f.any():
        return float("nan")
    i = len(f)
    while i > 0 and f[i - 1]:
        i -= 1
    return float(r["phis"][i]) if i < len(f) else float("nan")


def build(rep: Reproduction, fig: str) -> tuple[dict, dict, dict]:
    """(arrays, table columns, numbers + settings) of one figure from the stages."""
    cfg = rep.cfg
    if fig == "fig3":
        pt = rep.stage("snapshot")
        held = pt["held_snap"]  # (R, B, N)
        blocks = moving_block(held).ravel()
        s = cfg["snapshot"]
        arrays = dict(v=pt["v_mean"], v_err=pt["v_mean_err"], theta=pt["theta_end"],
                      k=pt["k_end"], held=held[-1, -1], omega=pt["omega_snap"][-1, -1],
                      moving_block=blocks, phi_s_deg=40.0, phi_deg=s["phi"])
        n = np.arange(1, s["N"] + 1)
        table = dict(layer=n, v=pt["v_mean"], v_err=pt["v_mean_err"], held_final=held[-1, -1].astype(int))
        nums = dict(moving_layers_top=float(blocks.mean()),
                    moving_layers_top_err=float(blocks.std(ddof=1) / math.sqrt(blocks.size)) if blocks.size > 1 else None,
                    moving_layers_snapshots=int(blocks.size),
                    free_layers_mean=float((~held).sum(-1).mean()),
                    H_b=pt["H_b"], H_b_err=pt["H_b_err"], v_N=float(pt["v_mean"][-1]),
                    Gamma_s=pt["Gamma_s"])
        return arrays, table, dict(numbers=nums, settings=dict(stage=s, run=pt["run"]))
    if fig == "fig4":
        r = rep.stage("profiles")
        v = r["v"]
        bottom = v[:, 0] > 1e-2 * np.maximum(v[:, -1], 1e-300)
        reach = float(r["phis"][np.argmax(bottom)]) if bottom.any() else float("nan")
        A, N = v.shape
        table = dict(phi_deg=np.repeat(r["phis"], N), layer=np.tile(np.arange(1, N + 1), A),
                     v=v.ravel(), v_err=r["v_err"].ravel())
        ratio = r["Gamma_b"] / np.where(r["Gamma_s"] != 0, r["Gamma_s"], np.nan)
        nums = dict(reach_bottom_deg=reach, Gamma_b_over_Gamma_s=dict(zip([f"{p:g}" for p in r["phis"]], ratio)),
                    H_b=dict(zip([f"{p:g}" for p in r["phis"]], r["H_b"])))
        arrays = dict(phis=r["phis"], v=v, v_err=r["v_err"], reach_bottom_deg=reach,
                      **{k: r[k] for k in ("H_b", "H_b_err", "Gamma_b", "Gamma_s")})
        return arrays, table, dict(numbers=nums, settings=dict(stage=_cfg_echo(cfg["profiles"]), run=r["run"]))
    if fig in ("fig5", "fig6", "hysteresis"):
        R = rep.stage("ramps")
        d, u = R["down"], R["up"]
        arrays, table = {}, {}
        for tag, x in (("down", d), ("up", u)):
            for k in ("phi_deg", "H_b", "H_s", "Gamma_b", "Gamma_s", "t"):
                arrays[f"{tag}_{k}"] = x[k]
                table[f"{tag}_{k}"] = x[k]
            arrays[f"{tag}_vN"] = x["v"][:, -1]
            arrays[f"{tag}_n_moving"] = n_moving(x["hops"])
        table = _pad(table)
        settings = dict(stage=cfg["ramps"], run=d["run"], rate_units="rad per time unit",
                        rate_deg=math.degrees(cfg["ramps"]["rate"]))
        nums = {}
        if fig == "fig5":
            g = np.linspace(7.0, 40.0, 200)
            arrays["one_grain_phi_deg"] = g
            arrays["one_grain_v"] = _one_grain(g)
            for tag, x in (("down", d), ("up", u)):
                v1 = _one_grain(x["phi_deg"])
                ratio = x["Gamma_s"] / v1
                nums[f"Gamma_s_over_one_grain_{tag}"] = dict(median=float(np.nanmedian(ratio)),
                                                             min=float(np.nanmin(ratio)),
                                                             max=float(np.nanmax(ratio)))
            lo = np.argmin(np.abs(u["phi_deg"] - cfg["ramps"]["lo"]))
            nums["Gamma_b_over_Gamma_s_at_16_up"] = float(u["Gamma_b"][lo] / u["Gamma_s"][lo]) if u["Gamma_s"][lo] else None
        if fig == "fig6":
            phis = np.radians(d["phi_deg"])
            est = d["Gamma_s"] ** 2 / (1 - np.cos(math.radians(40.0) - phis))
            arrays["trap_estimate_phi_deg"] = d["phi_deg"]
            arrays["trap_estimate_H"] = est
            lo = np.argmin(np.abs(u["phi_deg"] - cfg["ramps"]["lo"]))
            nums.update(H_b_at_16_up=float(u["H_b"][lo]), H_s_at_16_up=float(u["H_s"][lo]),
                        H_b_top_down=float(d["H_b"][0]), phi_top_down=float(d["phi_deg"][0]))
            nums["reversibility"] = _reversibility(d, u)
        if fig == "hysteresis":
            rr = rep.stage("rest")
            moved = (rr["held_frac"] < 1).any(-1) | (rr["hops"] != 0).any(-1)  # any release
            onset = float(rr["phi_deg"][np.argmax(moved)]) if moved.any() else float("nan")
            half = 0.5 * rr["window"] * abs(rr["rate"]) * 180 / math.pi
            for k in ("phi_deg", "H_b", "Gamma_s", "t"):
                arrays[f"rest_{k}"] = rr[k]
            arrays["rest_vN"] = rr["v"][:, -1]
            arrays["rest_n_moving"] = n_moving(rr["hops"])
            arrays["onset_deg"] = onset
            nums.update(onset_from_rest_deg=onset, onset_window_half_width_deg=half,
                        phi_d_down_deg=_ramp_stop(d))
            settings["rest"] = cfg["rest"]
            settings["rest_run"] = rr["run"]
        if fig == "fig5" or fig == "fig6":
            nums["phi_d_down_deg"] = _ramp_stop(d)
        return arrays, table, dict(numbers=nums, settings=settings)
    if fig == "fig7":
        prof = rep.stage("profiles")
        dn = rep.stage("depth_N")
        series = dict(dn)
        series[prof["N"]] = prof
        arrays, table = {}, {}
        for N in sorted(series):
            r = series[N]
            arrays[f"N{N}_phis"] = r["phis"]
            arrays[f"N{N}_H_b"] = r["H_b"]
            arrays[f"N{N}_H_b_err"] = r["H_b_err"]
            table.update({f"N{N}_{k}": v for k, v in _sweep_table("", r).items()})
        arrays["Ns"] = np.array(sorted(series))
        nums = {f"H_b_max_N{N}": float(np.nanmax(series[N]["H_b"])) for N in sorted(series)}
        return arrays, _pad(table), dict(numbers=nums, settings=dict(
            depth_N=_cfg_echo(cfg["depth_N"]), profiles=_cfg_echo(cfg["profiles"]),
            run=prof["run"]))
    if fig in FIG_SETS:
        arrays, table, nums = {}, {}, {}
        N = cfg["sets"]["N"]
        names = FIG_SETS[fig]
        for name in names:
            r = rep.stage(("set", name))
            flowing = _flowing(r)
            use, fit = _fit_set(r["phis"], r["H_b"], r["H_b_err"], flowing, N)
            arrays[f"{name}_phis"] = r["phis"]
            arrays[f"{name}_H_b"] = r["H_b"]
            arrays[f"{name}_H_b_err"] = r["H_b_err"]
            arrays[f"{name}_fit_used"] = use
            arrays[f"{name}_flowing"] = flowing
            if fit:
                arrays[f"{name}_fit"] = np.array([fit["alpha"], fit["alpha_err"], fit["phi_c"], fit["phi_c_err"]])
            table.update({f"{name}_{k}": v for k, v in _sweep_table("", r).items()})
            table[f"{name}_fit_used"] = use.astype(int)
            nums[name] = dict(params=SETS[name][0], fit=fit, phi_d_deg=_phi_d(r),
                              finite_depth_range_deg=(fit["phi_c"] - _phi_d(r)) if fit else None)
        arrays["sets"] = np.array(names)
        return arrays, _pad(table), dict(numbers=nums, settings=dict(stage=_cfg_echo(cfg["sets"]),
                                                                       ranges={n: SETS[n][1] for n in names},
                                                                       run=rep.stage(("set", names[0]))["run"]))
    if fig == "fig11":
        from .. import exact
        pt = rep.stage("snapshot")
        s = cfg["snapshot"]
        N = s["N"]
        v = pt["v_mean"]
        avg = np.asarray(exact.averaged_profile(N, math.radians(s["phi"]), math.radians(40.0), 1.0))
        z = np.arange(N)[::-1].astype(float)  # depth below the free surface, layer N at z = 0
        H = pt["H_b"]
        vN = float(v[-1])
        zz = np.linspace(0, N - 1, 200)
        shape = lambda p: np.where(zz < H, 1 - np.clip(zz / H, 0, 1) ** p, 0.0)
        arrays = dict(z=z, v_trap=v, v_trap_err=pt["v_mean_err"], v_averaged=avg, z_shape=zz,
                      viscous=vN * shape(2.0), bagnold=vN * shape(1.5),
                      linear=vN * np.clip(1 - zz / H, 0, None), H=H, vN=vN, phi_deg=s["phi"])
        table = dict(depth=z, v_trap=v, v_averaged=avg)
        g_avg = float(np.asarray(exact.averaged_velocity_gradient(math.radians(s["phi"]), math.radians(40.0), 1.0)))
        nums = dict(Gamma_averaged=g_avg, Gamma_s_trap=pt["Gamma_s"], H_b_trap=H,
                    averaged_rate_formula="Gamma = sqrt(sin(phi_s) sin(phi) / (phi_s rho)) sin(phi_s) / phi_s")
        return arrays, table, dict(numbers=nums, settings=dict(stage=s, run=pt["run"]))
    if fig == "metastable":
        M = rep.stage("metastable")
        r, rr = M["points"], M["ramp"]
        st = classify_top(r["hops_last"])  # (A, R)
        counts = np.stack([(st == i).sum(-1) for i in range(len(STATES))], -1)  # (A, 5)
        ramp_state = classify_top(rr["hops"])
        from .. import exact
        phi_d1 = math.degrees(float(exact.one_grain_threshold(math.radians(40.0), 1.0, 0.5)))
        rest_all = counts[:, 0] == counts.sum(-1)
        below = r["phis"][rest_all]
        # highest angle up to which every replica at every angle relaxed to rest
        k = 0
        while k < len(rest_all) and rest_all[k]:
            k += 1
        thresh = float(r["phis"][k - 1]) if k else float("nan")
        arrays = dict(phis=r["phis"], counts=counts, states=np.array(STATES),
                      ramp_phi_deg=rr["phi_deg"], ramp_state=ramp_state, ramp_vN=rr["v"][:, -1],
                      ramp_n_moving=n_moving(rr["hops"]), phi_d1_deg=phi_d1)
        table = dict(phi_deg=r["phis"], **{STATES[i].replace(" ", "_"): counts[:, i] for i in range(len(STATES))})
        seen = {f"{p:g}": [STATES[i] for i in range(len(STATES)) if counts[a, i]] for a, p in enumerate(r["phis"])}
        frozen = STATES[int(ramp_state[-1])]
        nums = dict(all_rest_up_to_deg=thresh, one_grain_threshold_deg=phi_d1, states_seen=seen,
                    ramp_final_state=frozen, ramp_final_phi_deg=float(rr["phi_deg"][-1]))
        return arrays, _pad(table), dict(numbers=nums, settings=dict(stage=_cfg_echo(cfg["metastable"]),
                                                                       run=r["run"], ramp_run=rr["run"]))
    if fig == "full_compare":
        r = rep.stage("full_compare")
        settings = {k: v for k, v in cfg["full_compare"].items() if k != "piles"}
        settings["methods"] = dict(full="event-driven (granjax.full.steady_point_full)",
                                   eq7="stickslip (granjax.ramp.steady_point)",
                                   protocol="descending staircase, same random starts")
        settings["piles"] = {str(N): _cfg_echo(p) for N, p in cfg["full_compare"]["piles"].items()}
        return dict(r["arrays"]), _pad(r["table"]), dict(numbers=r["numbers"], settings=settings)
    raise KeyError(fig)


def _fit_set(phis, H_b, H_b_err, flowing, N: int):
    """(points used, fit or None) of the guideline fit for one parameter set (Figs. 8-10).

    Weights: 1 / max(SE, 5 % of H_b)^2. A standard error from a few replicas is itself
    uncertain by tens of per cent and sometimes near zero by chance; unfloored, such a point
    dominates the fit (measured on the full run: two of four sets of Fig. 9 then ran to the
    edge of the phi_c search)."""
    from .fits import fit_divergence, fit_points
    use = fit_points(phis, H_b, N, flowing=flowing)
    if use.sum() < 3:
        return use, None
    err = np.maximum(np.nan_to_num(np.asarray(H_b_err, float), nan=0.0), 0.05 * np.abs(H_b))
    try:
        return use, fit_divergence(phis[use], H_b[use], err[use])
    except ValueError:
        return use, None


def refit(out) -> list[Path]:
    """Recompute the guideline fits of the parameter-set figures (Figs. 8-10) from their data
    in ``out`` and rewrite their data, meta and PNG, then ``out/comparison.md`` from every
    figure's meta.json. No simulation. Returns the PNGs rewritten."""
    out = Path(out)
    pngs = []
    for fig in FIG_SETS:
        if not (out / fig / "data.npz").is_file():
            continue
        _, arrays, meta = load_figure(out / fig)
        N = meta["settings"]["stage"]["N"]
        for name in np.asarray(arrays["sets"]).tolist():
            use, fit = _fit_set(arrays[f"{name}_phis"], arrays[f"{name}_H_b"],
                                arrays[f"{name}_H_b_err"], arrays[f"{name}_flowing"], N)
            arrays[f"{name}_fit_used"] = use
            arrays.pop(f"{name}_fit", None)
            if fit:
                arrays[f"{name}_fit"] = np.array([fit["alpha"], fit["alpha_err"], fit["phi_c"],
                                                  fit["phi_c_err"]])
            num = meta["numbers"][name]
            num["fit"] = fit
            num["finite_depth_range_deg"] = (fit["phi_c"] - num["phi_d_deg"]) \
                if fit and num.get("phi_d_deg") is not None else None
        meta["title"] = TITLES[fig]
        meta["refit"] = dict(date=_dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC"),
                             git=git_revision())
        _write_data(out / fig, arrays, meta)
        pngs.append(redraw(out / fig))
    metas = {f: load_figure(out / f)[2] for f in TITLES if (out / f / "meta.json").is_file()}
    if metas:
        any_meta = next(iter(metas.values()))
        (out / "comparison.md").write_text(comparison(metas, any_meta.get("command", ""),
                                                      any_meta.get("mode", "")))
    return pngs


def _ramp_stop(d):
    """Angle along a decreasing ramp below which at most 2 layers hop per window (the flow of
    the pile has stopped; footnote [9]'s top-layer states may survive)."""
    nm = n_moving(d["hops"])
    flow = nm >= 3
    if not flow.any():
        return float("nan")
    last = np.nonzero(flow)[0][-1]  # ramp goes down: the last flowing window
    return float(d["phi_deg"][last])


def _reversibility(d, u, lo=18.0):
    """Mean and largest |H_b(down) - H_b(up)| / mean over angles above ``lo`` where both
    ramps have windows (binned on the decreasing ramp's windows)."""
    pu, hu = u["phi_deg"], u["H_b"]
    diffs = []
    for p, h in zip(d["phi_deg"], d["H_b"]):
        if p < lo or p < pu.min() or p > pu.max():
            continue
        h2 = np.interp(p, pu, hu)
        m = 0.5 * (h + h2)
        if m > 0:
            diffs.append(abs(h - h2) / m)
    if not diffs:
        return None
    return dict(mean_rel_diff=float(np.mean(diffs)), max_rel_diff=float(np.max(diffs)),
                above_deg=lo, windows=len(diffs))


def _cfg_echo(s):
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in s.items()}


def _pad(table):
    n = max((np.size(v) for v in table.values()), default=0)
    out = {}
    for k, v in table.items():
        v = np.asarray(v).ravel()
        if v.size < n:
            v = np.concatenate([v.astype(float) if v.dtype.kind in "iub" else v,
                                np.full(n - v.size, np.nan)])
        out[k] = v
    return out


# ------------------------------------------------------------------------ writing / reading

def write_figure(out: Path, fig: str, arrays: dict, table: dict, meta: dict) -> Path:
    """DIR/fig/{data.npz, data.csv, meta.json} (atomically each) and the PNG."""
    d = Path(out) / fig
    d.mkdir(parents=True, exist_ok=True)
    cols = list(table)
    n = max((np.size(table[c]) for c in cols), default=0)
    with open(d / "data.csv.tmp", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for i in range(n):
            w.writerow([_cell(table[c], i) for c in cols])
    os.replace(d / "data.csv.tmp", d / "data.csv")
    _write_data(d, arrays, meta)
    return redraw(d)


def _write_data(d: Path, arrays: dict, meta: dict) -> None:
    """d/data.npz and d/meta.json, each atomically (a temporary file, then os.replace)."""
    np.savez(d / "data.tmp.npz", **{k: np.asarray(v) for k, v in arrays.items()})
    os.replace(d / "data.tmp.npz", d / "data.npz")
    with open(d / "meta.json.tmp", "w") as f:
        json.dump(jsonable(meta), f, indent=1, allow_nan=False)
    os.replace(d / "meta.json.tmp", d / "meta.json")


def _cell(col, i):
    col = np.asarray(col).ravel()
    if i >= col.size:
        return ""
    x = col[i]
    if isinstance(x, (np.floating, float)):
        return "" if not np.isfinite(x) else repr(float(x))
    return x.item() if isinstance(x, np.generic) else x


def load_figure(path) -> tuple[str, dict, dict]:
    """(figure name, arrays, meta) from DIR/fig (or DIR/fig/data.npz)."""
    p = Path(path)
    if p.is_file():
        p = p.parent
    if not (p / "data.npz").is_file() or not (p / "meta.json").is_file():
        raise ValueError(f"path = {str(path)!r} holds no figure data (data.npz and meta.json)")
    meta = json.loads((p / "meta.json").read_text())
    with np.load(p / "data.npz", allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    return meta["figure"], arrays, meta


def redraw(path, png: str | os.PathLike | None = None) -> Path:
    """Draw the figure of DIR/fig from its data (no simulation); returns the PNG path."""
    from .. import plots
    fig, arrays, meta = load_figure(path)
    p = Path(path)
    p = p.parent if p.is_file() else p
    target = Path(png) if png else p / f"{fig}.png"
    plots.draw_figure(fig, arrays, meta, target)
    return target


# ------------------------------------------------------------------------ comparison

def _fmt(x, err=None, unit="", prec=3):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    s = f"{x:.{prec}g}"
    if err is not None and isinstance(err, (int, float)) and math.isfinite(err):
        s += f" +- {err:.2g}"
    return s + unit


def comparison(metas: dict, cmd: str, mode: str) -> str:
    """The paper's stated numbers beside ours (markdown)."""
    rows = []
    get = lambda f, *ks: _dig(metas.get(f, {}).get("numbers", {}), ks)

    def row(what, paper, ours, fig, note=""):
        rows.append(f"| {what} | {paper} | {ours} | {fig} | {note} |")

    if "fig3" in metas:
        row("moving layers at the surface at 24 deg (contiguous free layers, snapshots)", "7",
            _fmt(get("fig3", "moving_layers_top"), get("fig3", "moving_layers_top_err")),
            "fig3", f"{get('fig3', 'moving_layers_snapshots')} snapshots; H_b = "
                    f"{_fmt(get('fig3', 'H_b'), get('fig3', 'H_b_err'))}")
    if "fig4" in metas:
        row("flow reaches the bottom (v_1 > 1% of v_N)", "~25 deg",
            _fmt(get("fig4", "reach_bottom_deg"), unit=" deg"), "fig4", "random start, fixed angle")
        rat = get("fig4", "Gamma_b_over_Gamma_s") or {}
        hi = [k for k in rat if float(k) >= 32]
        if hi:
            row("profile linear again above ~32-33 deg (Gamma_b / Gamma_s)", "-> 1",
                ", ".join(f"{_fmt(rat[k])} at {k}" for k in hi), "fig4", "")
        Hb = get("fig4", "H_b") or {}
        if Hb:
            k = max(Hb, key=float)
            row("H_b at the largest angle", "-> N", f"{_fmt(Hb[k])} at {k} deg", "fig4", "")
    if "fig6" in metas:
        row("H at 16 deg (increasing ramp)", "3", f"H_b {_fmt(get('fig6', 'H_b_at_16_up'))}, "
            f"H_s {_fmt(get('fig6', 'H_s_at_16_up'))}", "fig6", "")
        rv = get("fig6", "reversibility")
        if rv:
            row("reversible above 16 deg: |H_b(down) - H_b(up)| / H_b", "reversible",
                f"mean {_fmt(rv['mean_rel_diff'])}, max {_fmt(rv['max_rel_diff'])} above {rv['above_deg']:g} deg",
                "fig6", "")
    if "fig5" in metas:
        g = get("fig5", "Gamma_s_over_one_grain_down")
        if g:
            row("Gamma_s ~ velocity of one grain (ratio, decreasing ramp)", "~1",
                f"median {_fmt(g['median'])} (range {_fmt(g['min'])} to {_fmt(g['max'])})", "fig5", "")
        row("Gamma_b = Gamma_s at 16 deg (profile strictly linear)", "1",
            _fmt(get("fig5", "Gamma_b_over_Gamma_s_at_16_up")), "fig5", "ratio on the increasing ramp")
    for f in ("fig5", "fig6", "hysteresis"):
        if f in metas:
            row("phi_d: flow stops on the decreasing ramp (< 3 layers with >= 2 hops per window)", "~16 deg",
                _fmt(get(f, "phi_d_down_deg"), unit=" deg"), f, "")
            break
    if "hysteresis" in metas:
        row("motion from rest starts at phi_s", "40 deg",
            _fmt(get("hysteresis", "onset_from_rest_deg"), unit=" deg") +
            f" (window half-width {_fmt(get('hysteresis', 'onset_window_half_width_deg'))} deg)",
            "hysteresis", "first window in which any layer leaves its trap")
    fits = {}
    for f in ("fig8", "fig9", "fig10"):
        for name, d in (metas.get(f, {}).get("numbers", {}) or {}).items():
            fits[name] = d
    for name, d in fits.items():
        fit = d.get("fit")
        if fit:
            row(f"fit H_b = alpha sin(phi)/sin(phi_c - phi), set {name}", "alpha ~ 2.5",
                f"alpha {_fmt(fit['alpha'], fit['alpha_err'])}, phi_c {_fmt(fit['phi_c'], fit['phi_c_err'], ' deg')}",
                "fig8-10", f"{fit['n']} points; phi_d (flow survives) {_fmt(d.get('phi_d_deg'), unit=' deg')}"
                + ("; phi_c at the search bound: no divergence resolved" if fit.get("at_bound") else ""))
    def pc(n):  # only a resolved divergence counts (not a fit stuck at its search bound)
        fit = (fits.get(n) or {}).get("fit")
        return fit["phi_c"] if fit and not fit.get("at_bound") else None
    for a, b, what, paper in (("ref", "rho2", "phi_c: rho 1 -> 2", "increases"),
                              ("phis35", "phis50", "phi_c: phi_s 35 -> 50 deg", "increases"),
                              ("J0.25", "J1", "phi_c: J 0.25 -> 1", "decreases")):
        if pc(a) is not None and pc(b) is not None:
            dlt = pc(b) - pc(a)
            row(what, paper, f"{'increases' if dlt > 0 else 'decreases'} ({_fmt(pc(a))} -> {_fmt(pc(b))} deg)",
                "fig8-10", "")
    for n, paper in (("ref", "9 deg"), ("rho2", "5.5 deg")):
        d = fits.get(n)
        if d and d.get("finite_depth_range_deg") is not None and pc(n) is not None:
            row(f"finite-depth range phi_c - phi_d, set {n}", paper, _fmt(d["finite_depth_range_deg"], unit=" deg"),
                "fig8", "phi_c from the fit, phi_d: lowest angle from which > 2 layers keep hopping")
    if "metastable" in metas:
        row("below ~6.5 deg every initial condition relaxes to rest", "6.5 deg",
            f"all replicas at rest up to {_fmt(get('metastable', 'all_rest_up_to_deg'), unit=' deg')}; "
            f"one-grain threshold phi_d1 = {_fmt(get('metastable', 'one_grain_threshold_deg'), unit=' deg', prec=4)}",
            "metastable", "random starts, state of the last batch")
        row("metastable states between 6.5 and 16 deg", "4 states",
            "; ".join(f"{k}: {', '.join(v)}" for k, v in (get("metastable", "states_seen") or {}).items()),
            "metastable", f"decreasing ramp froze in: {get('metastable', 'ramp_final_state')}")
    if "full_compare" in metas:
        one = get("full_compare", "one_grain") or {}
        row("one grain: phi_d of the full model (Eqs. 3-6) vs Eq. (7)", "Eq. (7) 'does not change the overall dynamics'",
            f"full {_fmt(one.get('phi_d_full_deg'), unit=' deg')}, Eq. (7) rho = 1 {_fmt(one.get('phi_d_rho1_deg'), unit=' deg')}",
            "full_compare", f"restitution of one grain {_fmt(one.get('restitution'))}")
        row("effective rho ~ sin^2(phi_s)/phi_s (one grain)", _fmt(one.get("rho_paper")),
            f"rho matching the full model's phi_d: {_fmt(one.get('rho_fit_phi_d'))}", "full_compare",
            "rho matching the velocity: see the figure (angle dependent)")
        for N, d in sorted((get("full_compare", "piles") or {}).items(), key=lambda kv: int(kv[0])):
            f, e = d.get("full", {}), d.get("rho1", {})
            row(f"N = {N}: phi_d (rest, flow] full vs Eq. (7) rho = 1", "~16 deg (Eq. (7), N = 50)",
                f"full ({_fmt(f.get('phi_d_rest_deg'))}, {_fmt(f.get('phi_d_flow_deg'))}], "
                f"Eq. (7) ({_fmt(e.get('phi_d_rest_deg'))}, {_fmt(e.get('phi_d_flow_deg'))}] deg",
                "full_compare", "descending staircase; n/a: not bracketed by the grid")
            row(f"N = {N}: phi_c (H_b = N/2) full vs Eq. (7) rho = 1", "no full-model runs",
                f"full {_fmt(f.get('phi_half_deg'), f.get('phi_half_err_deg'), ' deg')}, "
                f"Eq. (7) {_fmt(e.get('phi_half_deg'), e.get('phi_half_err_deg'), ' deg')}",
                "full_compare", "")
    head = [f"# Paper vs granjax ({mode} mode)", "",
            f"Command: `{cmd}`", "",
            "Our numbers come from the accurate stick-slip integrator (float64); the paper used a "
            "fixed-step RK4 whose statistics move with dt (README). Error bars are standard errors "
            "(replicas, else batch means). Quick-mode numbers are a smoke test, not the paper's "
            "statistics.", "",
            "| quantity | paper | ours | figure | note |", "|---|---|---|---|---|"]
    return "\n".join(head + rows) + "\n"


def _dig(d, ks):
    for k in ks:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


# ------------------------------------------------------------------------ entry

def tiny_config(dt: float = 0.01, seed: int = 0) -> dict:
    """Seconds-long settings of every stage (tests of the pipeline only: meaningless numbers)."""
    cfg = config(True, dt=dt, seed=seed)
    cfg.update(
        mode="tiny",
        snapshot=dict(N=6, phi=24.0, t_transient=5, t_average=10, replicas=2, batches=2),
        profiles=dict(N=6, phis=_grid(16, 34, 9), t_transient=5, t_average=10, replicas=1, batches=2),
        ramps=dict(N=4, rate=2e-3, window=10, t_prepare=5, hi=35.0, lo=16.0),
        rest=dict(N=4, phi_from=38.0, phi_to=41.0, rate=2e-3, window=5),
        depth_N=dict(Ns=(4,), phis=_grid(16, 34, 9), t_transient=5, t_average=10, replicas=1, batches=2),
        sets=dict(N=4, step=6.0, t_transient=5, t_average=10, replicas=1, batches=2),
        metastable=dict(N=4, phis=_grid(4, 16, 6), t_transient=5, t_average=10, replicas=2,
                        batches=2, ramp_from=16.0, ramp_to=4.0, rate=2e-3, window=10, t_prepare=5),
        full_compare=dict(cfg["full_compare"], one_grain=(16.0, 40.0, 24.0),
                          piles={4: dict(phis=[30.0, 18.0], t_transient=3.0, t_average=4.0,
                                         replicas=2, batches=2)},
                          profile_phis=[18.0, 30.0]))
    return cfg


def run(out, *, quick: bool, only=None, dt: float = 0.01, seed: int = 0, progress: bool = True,
        resume: bool = False, cmd: str = "", log=None, cfg: dict | None = None) -> dict:
    """Run the stages of the chosen figures and write everything under ``out``. Returns the
    summary (figures written, stage wall times, total). ``cfg`` overrides ``config(quick)``
    (e.g. ``tiny_config()`` in tests)."""
    figs = parse_only(only) if isinstance(only, (str, type(None))) else tuple(only)
    log = log or sys.stderr
    cfg = cfg or config(quick, dt=dt, seed=seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rep = Reproduction(cfg, out, progress=progress, resume=resume, log=log)
    plan = estimate(cfg, figs)
    log.write(f"granjax reproduce ({cfg['mode']}): {len(figs)} figures, {len(plan)} stages, "
              f"estimated {sum(r['estimate_s'] for r in plan) + COMPILE_S * len(plan):.0f} s\n")
    ver, git = versions(), git_revision()
    metas = {}
    for fig in figs:
        arrays, table, info = build(rep, fig)
        meta = dict(figure=fig, title=TITLES[fig], paper="Andreotti & Douady, Phys. Rev. E 63, 031305 (2001)",
                    mode=cfg["mode"], command=cmd, method="stickslip", precision="float64",
                    dt=cfg["dt"], seed=cfg["seed"], units=dict(angles="deg", time="(d/g)^1/2",
                                                               velocity="(g d)^1/2",
                                                               ramp_rate="rad per time unit"),
                    versions=ver, git=git,
                    date=_dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC"),
                    stage_wall_s={k: v for k, v in rep.walls.items()}, **info)
        png = write_figure(out, fig, arrays, table, meta)
        metas[fig] = meta
        log.write(f"  wrote {png}\n")
    wall = time.perf_counter() - t0
    (out / "comparison.md").write_text(comparison(metas, cmd, cfg["mode"]))
    summary = dict(mode=cfg["mode"], figures=list(figs), stage_wall_s=rep.walls, wall_s=wall,
                   plan=plan, versions=ver, git=git, command=cmd)
    (out / "summary.json").write_text(json.dumps(jsonable(summary), indent=1))
    log.write(f"granjax reproduce: done in {wall:.1f} s wall ("
              + ", ".join(f"{k} {v:.1f} s" for k, v in rep.walls.items()) + f"); see {out / 'comparison.md'}\n")
    return summary
