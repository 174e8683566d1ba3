"""The simulations behind the figures: ``Reproduction`` runs each *stage* once (memoised) and
checkpoints it.

Stages (settings: ``granjax.reproduce.config``): ``snapshot`` (one steady point at 24 deg),
``profiles`` and ``depth_N`` (steady sweeps in angle), ``("set", name)`` (a sweep of a
parameter set of Figs. 8-10), ``ramps`` (decreasing and increasing ramps from random starts),
``rest`` (an increasing ramp from rest), ``metastable`` (random starts at low angles, and a
decreasing ramp) and ``full_compare`` (``granjax.full.compare.figure_data``).

Steady points run one pile at a time (``granjax.ramp.steady_point``; see that module for why
not vmapped), ramps through ``granjax.ramp.ramp`` (phi' in rad per time unit). A sweep is
checkpointed after every angle and a ramp after every window, under ``out/.state``; with
``resume`` a stage continues from its checkpoint to the numbers of an uninterrupted run.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import checkpoint, ramp
from ..drivers import run_echo
from ..full import compare as full_compare
from ..params import Params, RunSpec
from ..progress import Progress
from .config import SETS, set_phis, stage_name

__all__ = ["Reproduction"]


class Reproduction:
    """Runs the stages of ``granjax reproduce`` (each once, memoised) and records their wall
    times.

    Args:
        cfg: the settings of every stage (``config`` / ``tiny_config``).
        out: the output folder; checkpoints go to ``out/.state``.
        progress: draw progress bars (stderr).
        resume: continue every stage from its checkpoint where one exists.
        log: a writable text stream for messages (default stderr).

    Attributes:
        cache: ``{stage key: result}`` of the stages run.
        walls: ``{stage name: wall seconds}``.
    """

    def __init__(self, cfg: dict, out, *, progress: bool = True, resume: bool = False,
                 log=None):
        self.cfg, self.out, self.progress, self.resume = cfg, Path(out), progress, resume
        self.cache: dict = {}
        self.walls: dict = {}
        self.log = log or sys.stderr

    def stage(self, st):
        """The result of a stage, run on first use.

        Args:
            st: a stage key (``granjax.reproduce.config.stages_for``).

        Returns:
            the stage's result: a steady point dict (``snapshot``), a sweep dict
            (``profiles``, ``("set", name)``: phis (A,) deg, H_b, H_s, Gamma_b, Gamma_s, Q, E
            and errors (A,), v, v_err (A, N), hops_last (A, R, N), held_snap, run, N),
            ``{N: sweep}`` (``depth_N``), ``dict(down, up, N)`` of ramps (``ramps``), a ramp
            (``rest``), ``dict(points, ramp)`` (``metastable``) or ``dict(arrays, table,
            numbers)`` (``full_compare``).
        """
        if st in self.cache:
            return self.cache[st]
        t0 = time.perf_counter()
        fn = {"snapshot": self._snapshot, "profiles": self._profiles, "depth_N": self._depth_N,
              "ramps": self._ramps, "rest": self._rest, "metastable": self._metastable,
              "full_compare": self._full_compare}
        res = fn[st]() if isinstance(st, str) else self._set(st[1])
        self.walls[stage_name(st)] = time.perf_counter() - t0
        self.cache[st] = res
        return res

    # -- helpers
    def _run(self, **kw):
        c = self.cfg
        return RunSpec(dt=c["dt"], seed=c["seed"], **kw)

    def _params(self, N, phi, **over):
        base = dict(N=N, phi=phi, phi_s=40.0, rho=1.0, J=0.5)
        base.update(over)
        return Params.from_degrees(**base)

    def _bar(self, stage, total_steps):
        return Progress(total_steps, f"{stage_name(stage):<12}", self.progress)

    def _ckpt(self, name):
        d = self.out / ".state"
        d.mkdir(parents=True, exist_ok=True)
        return d / f"{name}.npz"

    def _sweep(self, stage, N, phis, s, over=None, protocol="descending"):
        """Steady points at the angles ``phis`` (one pile at a time). ``descending``: each
        replica starts randomly at the largest angle and every lower angle continues from the
        end of the previous one (a staircase ramp: the deep layers, set moving by a random
        start, need thousands of time units to stop at low angles otherwise); ``random``: a
        fresh random start at every angle."""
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
        ck = self._ckpt(f"sweep_{stage_name(stage)}_N{N}")
        first = self._params(N, float(order[0]), **(over or {}))
        settings = dict(stage=stage_name(stage), N=N, phis=[float(x) for x in order],
                        over=over or {}, protocol=protocol, run=_run_echo_with_chunk(run),
                        base=_params_echo(first))
        pts, carries = {}, None
        if self.resume and ck.exists():
            pts, carries = _load_points(ck, settings, first, run)
            bar.update(len(pts) * steps // len(phis))
            if pts:
                self.log.write(f"  {stage_name(stage)} N={N}: resumed {len(pts)} of {len(phis)} angles from {ck}\n")
        if protocol != "descending":
            carries = None
        try:
            for phi in order:
                if float(phi) in pts:
                    continue
                pt = ramp.steady_point(self._params(N, float(phi), **(over or {})), run, bar, carries)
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
        res["run"] = _run_echo_with_chunk(run) | dict(protocol=protocol)
        res["N"] = N
        res["_points"] = pts
        return res

    def _ramp(self, label, N, start, **kw):
        run = self._run(start=start)
        return ramp.ramp(self._params(N, kw["phi_from_deg"]), run, checkpoint=self._ckpt(label),
                         resume=self.resume, progress=self.progress, label=f"{label:<12}", **kw) | \
            dict(run=_run_echo_with_chunk(run))

    # -- the stages
    def _snapshot(self):
        s = self.cfg["snapshot"]
        p = self._params(s["N"], s["phi"])
        run = self._run(t_transient=s["t_transient"], t_average=s["t_average"],
                        replicas=s["replicas"], batches=s["batches"])
        run.check_stable(p)
        bar = self._bar("snapshot", s["replicas"] * (run.n_steps(s["t_transient"]) + run.n_steps(s["t_average"])))
        try:
            pt = ramp.steady_point(p, run, bar)
        finally:
            bar.close()
        pt["run"] = _run_echo_with_chunk(run)
        return pt

    def _profiles(self):
        s = self.cfg["profiles"]
        return self._sweep("profiles", s["N"], s["phis"], s)

    def _depth_N(self):
        s = self.cfg["depth_N"]
        return {N: self._sweep("depth_N", N, s["phis"], s) for N in s["Ns"]}

    def _set(self, name):
        s = self.cfg["sets"]
        return self._sweep(("set", name), s["N"], set_phis(self.cfg, name), s, SETS[name][0])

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
        """Both models along the same descending staircase (``granjax.full.compare``)."""
        s = self.cfg["full_compare"]
        steps = sum(len(p["phis"]) * p["replicas"] * 3 * round((p["t_transient"] + p["t_average"]) / self.cfg["dt"])
                    for p in s["piles"].values())
        bar = self._bar("full_compare", steps)
        try:
            arrays, table, nums = full_compare.figure_data(
                dict(s, dt=self.cfg["dt"]), seed=self.cfg["seed"], bar=bar,
                checkpoint=self.out / ".state", resume=self.resume)
        finally:
            bar.close()
        return dict(arrays=arrays, table=table, numbers=nums)

    def _metastable(self):
        s = self.cfg["metastable"]
        pts = self._sweep("metastable", s["N"], s["phis"], s, protocol="random")
        low = self._ramp("ramp_low", s["N"], "random", phi_from_deg=s["ramp_from"],
                         phi_to_deg=s["ramp_to"], rate=s["rate"], window=s["window"],
                         t_prepare=s["t_prepare"])
        return dict(points=pts, ramp=low)


def _run_echo_with_chunk(run: RunSpec) -> dict:
    """``granjax.drivers.run_echo`` of a run plus its ``chunk`` (steps per compiled chunk, which
    the one-pile steady points and ramps record in their settings and meta.json)."""
    d = run_echo(run)
    d["chunk"] = run.chunk
    return d


def _params_echo(p) -> dict:
    return dict(N=p.N, phi_s=float(p.phi_s), rho=float(p.rho), J=float(p.J))


# ------------------------------------------------------------------------ sweep checkpoints

_SEP = "__"  # entry names in a points checkpoint: p{i}__{key}[__{sub}]


def _save_points(path, pts: list, settings: dict) -> None:
    """Checkpoint the finished angles of a steady sweep (``ramp.steady_point`` dicts, in
    sweep order), their replicas' end states included, atomically (``checkpoint.save``)."""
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
    f = checkpoint.load(path, settings, required=("n_points",))
    template = ramp.start(params, run, 0)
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
