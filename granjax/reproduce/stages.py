"""The simulations behind the figures: ``Reproduction`` runs each *stage* once (memoised) and
checkpoints it.

Stages (settings: ``granjax.reproduce.config``): ``snapshot`` (one steady point at 24 deg),
``profiles`` and ``depth_N`` (steady sweeps in angle), ``("set", name)`` (a sweep of a
parameter set of Figs. 8-10), ``ramps`` (decreasing and increasing ramps from random starts),
``rest`` (an increasing ramp from rest), ``metastable`` (random starts at low angles, and a
decreasing ramp) and ``full_compare`` (``granjax.full.compare.figure_data``).

Steady points run as batches (``steady_points``): every replica of a staircase step (and, for
Figs. 8-10, of every parameter set the chosen figures need) or every angle x replica of a
random-start sweep in one batched call, laid out as ``RunSpec.batching`` says and split over
every visible device (``granjax.sharding``; the CLI makes one CPU device per core). Each pile
does the arithmetic of ``granjax.ramp.steady_point``, so its numbers are that function's.
Ramps run through ``granjax.ramp.ramp`` (phi' in rad per time unit), the seeds of the
descending ramp together as one batch (``ramp_batch``, each seed's numbers those of
``ramp.ramp``). A sweep is checkpointed
after every batch (a staircase step: one angle of each sweep run together) and a ramp after
every window, under ``out/.state``; with ``resume`` a stage continues from its checkpoint to
the numbers of an uninterrupted run.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

from .. import checkpoint, ramp, sharding
from ..drivers import (
    Carry,
    SimulationError,
    default_dtype,
    raise_if_bad,
    run_echo,
    split_run,
    steps_static,
)
from ..full import compare as full_compare
from ..observables import summarize
from ..params import Params, RunSpec
from ..progress import Progress
from .config import SETS, set_phis, stage_name

__all__ = ["Reproduction", "steady_points", "ramp_batch"]


class Reproduction:
    """Runs the stages of ``granjax reproduce`` (each once, memoised) and records their wall
    times.

    Args:
        cfg: the settings of every stage (``config`` / ``tiny_config``).
        out: the output folder; checkpoints go to ``out/.state``.
        progress: draw progress bars (stderr).
        resume: continue every stage from its checkpoint where one exists.
        log: a writable text stream for messages (default stderr).
        plan: the stage keys that will be asked for (``config.stages_for``): the parameter
            sets among them run together, as one batch, when the first is asked for.
        devices: the devices of the batches (``granjax.sharding``; default ``"auto"``: every
            visible one).

    Attributes:
        cache: ``{stage key: result}`` of the stages run.
        walls: ``{stage name: wall seconds}`` (parameter sets run together share their wall
            time in proportion to their angles).
    """

    def __init__(self, cfg: dict, out, *, progress: bool = True, resume: bool = False,
                 log=None, plan=None, devices="auto"):
        self.cfg, self.out, self.progress, self.resume = cfg, Path(out), progress, resume
        self.cache: dict = {}
        self.walls: dict = {}
        self.log = log or sys.stderr
        self.plan, self.devices = list(plan or []), devices

    def stage(self, st):
        """The result of a stage, run on first use.

        Args:
            st: a stage key (``granjax.reproduce.config.stages_for``).

        Returns:
            the stage's result: a steady point dict (``snapshot``), a sweep dict
            (``profiles``, ``("set", name)``: phis (A,) deg, H_b, H_s, Gamma_b, Gamma_s, Q, E
            and errors (A,), v, v_err (A, N), hops_last (A, R, N), held_snap, run, N),
            ``{N: sweep}`` (``depth_N``), ``dict(down, downs, up, naive, N)`` of ramps (``ramps``:
            ``downs`` one per seed, ``down`` the first; ``naive`` {dt: ramp or dict(error)}), a ramp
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
        self.walls.setdefault(stage_name(st), time.perf_counter() - t0)
        self.cache[st] = res
        return res

    # -- helpers
    def _run(self, **kw):
        c = self.cfg
        return RunSpec(**(dict(dt=c["dt"], seed=c["seed"]) | kw))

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
        """Steady points at the angles ``phis`` (``_sweeps`` of this one sweep)."""
        return self._sweeps([dict(stage=stage, N=N, phis=phis, over=over)], s, protocol)[0]

    def _sweeps(self, jobs, s, protocol="descending"):
        """Steady sweeps run together (each job: ``stage``, ``N``, ``phis``, ``over``, all with
        the settings ``s``), every replica of every sweep in one batch (``steady_points``).
        ``descending``: each replica starts randomly at the largest angle and every lower angle
        continues from the end of the previous one (a staircase ramp: the deep layers, set
        moving by a random start, need thousands of time units to stop at low angles
        otherwise); the batch is one step of every staircase (a sweep that has finished keeps
        the batch's shape with padding). ``random``: a fresh random start at every angle, all
        the angles in one batch."""
        run = self._run(t_transient=s["t_transient"], t_average=s["t_average"],
                        replicas=s["replicas"], batches=s["batches"])
        per_angle = s["replicas"] * (run.n_steps(s["t_transient"]) + run.n_steps(s["t_average"]))
        sweeps, done = [], 0
        for job in jobs:
            stage, N, phis, over = job["stage"], job["N"], job["phis"], job["over"] or {}
            for phi in phis:
                run.check_stable(self._params(N, float(phi), **over))
            order = sorted(phis, reverse=True) if protocol == "descending" else list(phis)
            # One checkpoint per sweep, rewritten (atomically) after every batch: a crash or
            # Ctrl-C loses at most the batch in progress; --resume reloads the finished angles
            # and the staircase's end states and continues to the numbers of an uninterrupted
            # run.
            ck = self._ckpt(f"sweep_{stage_name(stage)}_N{N}")
            first = self._params(N, float(order[0]), **over)
            settings = dict(stage=stage_name(stage), N=N, phis=[float(x) for x in order],
                            over=over, protocol=protocol, run=_run_echo_with_chunk(run),
                            base=_params_echo(first))
            pts, carries = {}, None
            if self.resume and ck.exists():
                pts, carries = _load_points(ck, settings, first, run)
                done += len(pts) * per_angle
                if pts:
                    self.log.write(f"  {stage_name(stage)} N={N}: resumed {len(pts)} of {len(phis)} angles from {ck}\n")
            sweeps.append(dict(job=job, over=over, order=order, ck=ck, settings=settings, pts=pts,
                               carries=carries if protocol == "descending" else None))
        bar = self._bar(jobs[0]["stage"], sum(len(j["phis"]) for j in jobs) * per_angle)
        bar.update(done)
        try:
            rows = None
            while True:
                groups, owners = [], []
                for sw in sweeps:
                    todo = [phi for phi in sw["order"] if float(phi) not in sw["pts"]]
                    for phi in (todo[:1] if protocol == "descending" else todo):
                        groups.append((self._params(sw["job"]["N"], float(phi), **sw["over"]),
                                       sw["carries"]))
                        owners.append((sw, float(phi)))
                if not groups:
                    break
                rows = rows or len(groups) * run.replicas  # a shrinking batch keeps its shape
                for (sw, phi), pt in zip(owners, steady_points(groups, run, bar,
                                                               devices=self.devices, rows=rows)):
                    if protocol == "descending":
                        sw["carries"] = pt["carries"]
                    sw["pts"][phi] = pt
                for sw in {id(sw): sw for sw, _ in owners}.values():
                    _save_points(sw["ck"], [sw["pts"][float(x)] for x in sw["order"]
                                            if float(x) in sw["pts"]], sw["settings"])
        finally:
            bar.close()
        return [_sweep_result(sw, run, protocol) for sw in sweeps]

    def _ramp(self, label, N, start, run_kw=None, **kw):
        run = self._run(start=start, **(run_kw or {}))
        return ramp.ramp(self._params(N, kw["phi_from_deg"]), run, checkpoint=self._ckpt(label),
                         resume=self.resume, progress=self.progress, label=f"{label:<12}", **kw) | \
            dict(run=_run_echo_with_chunk(run), replica=kw.get("replica", 0))

    def _ramps_together(self, label, N, replicas, **kw):
        """``_ramp`` of several replicas of one schedule, run as one batch (``ramp_batch``)."""
        run = self._run(start="random")
        replicas = list(replicas)
        if len(replicas) == 1:
            return [self._ramp(label, N, "random", replica=replicas[0], **kw)]
        res = ramp_batch(self._params(N, kw["phi_from_deg"]), run, replicas,
                         devices=self.devices, resume=self.resume,
                         checkpoint=self._ckpt(f"{label}_batch"), progress=self.progress,
                         label=f"{label:<12}", **kw)
        return [r | dict(run=_run_echo_with_chunk(run), replica=rep)
                for r, rep in zip(res, replicas)]

    # -- the stages
    def _snapshot(self):
        s = self.cfg["snapshot"]
        p = self._params(s["N"], s["phi"])
        run = self._run(t_transient=s["t_transient"], t_average=s["t_average"],
                        replicas=s["replicas"], batches=s["batches"])
        run.check_stable(p)
        bar = self._bar("snapshot", s["replicas"] * (run.n_steps(s["t_transient"]) + run.n_steps(s["t_average"])))
        try:
            pt = steady_points([(p, None)], run, bar, devices=self.devices)[0]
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
        """A parameter set's sweep, run together with the other sets of ``plan`` not run yet
        (one batch; each gets its share of the wall time, by its number of angles)."""
        s = self.cfg["sets"]
        names = [name] + [st[1] for st in self.plan if isinstance(st, tuple) and st[1] != name
                          and st not in self.cache]
        t0 = time.perf_counter()
        res = self._sweeps([dict(stage=("set", n), N=s["N"], phis=set_phis(self.cfg, n),
                                 over=SETS[n][0]) for n in names], s)
        wall, sizes = time.perf_counter() - t0, [len(r["phis"]) for r in res]
        for n, r, a in zip(names, res, sizes):
            self.cache[("set", n)] = r
            self.walls[stage_name(("set", n))] = wall * a / sum(sizes)
        return res[0]

    def _ramps(self):
        """Descending ramps hi -> lo_down (``replicas`` seeds: replica r of the run's seed),
        the increasing ramp lo_up -> hi, and the naive scheme on the first descending ramp at
        each of ``naive_dts`` (a blow-up is kept as ``dict(error=...)``)."""
        s = self.cfg["ramps"]
        common = dict(rate=s["rate"], window=s["window"], t_prepare=s["t_prepare"])
        lo_down, lo_up = s.get("lo_down", s["lo"]), s.get("lo_up", s["lo"])
        downs = self._ramps_together("ramp_down", s["N"], range(s.get("replicas", 1)),
                                     phi_from_deg=s["hi"], phi_to_deg=lo_down, **common)
        up = self._ramp("ramp_up", s["N"], "random", phi_from_deg=lo_up, phi_to_deg=s["hi"], **common)
        naive = {}
        for dt in s.get("naive_dts", ()):
            try:
                naive[float(dt)] = self._ramp(f"ramp_naive_dt{dt:g}", s["N"], "random",
                                              run_kw=dict(method="naive", dt=float(dt)),
                                              phi_from_deg=s["hi"], phi_to_deg=lo_down, **common)
            except (SimulationError, ValueError) as e:  # a blow-up, or above the step limit
                self.log.write(f"  naive ramp at dt = {dt:g}: {' '.join(str(e).split())}\n")
                naive[float(dt)] = dict(error=" ".join(str(e).split()), dt=float(dt))
        return dict(down=downs[0], downs=downs, up=up, naive=naive, N=s["N"])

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


def _sweep_result(sw: dict, run: RunSpec, protocol: str) -> dict:
    """A finished sweep of ``Reproduction._sweeps`` as its stage's dict."""
    phis = sw["job"]["phis"]
    pts = [sw["pts"][float(p)] for p in phis]
    keys = ("H_b", "H_b_err", "H_s", "H_s_err", "Gamma_b", "Gamma_b_err", "Gamma_s",
            "Gamma_s_err", "Q", "E")
    res = {k: np.array([p[k] for p in pts], float) for k in keys}
    res["phis"] = np.asarray(phis, float)
    res["v"] = np.stack([p["v_mean"] for p in pts])
    res["v_err"] = np.stack([p["v_mean_err"] for p in pts])
    res["hops_last"] = np.stack([p["hops_batches"][:, -1] for p in pts])  # (A, R, N)
    res["held_snap"] = np.stack([p["held_snap"] for p in pts])
    res["run"] = _run_echo_with_chunk(run) | dict(protocol=protocol)
    res["N"] = sw["job"]["N"]
    res["_points"] = pts
    return res


# ------------------------------------------------------------------------ batched steady points

def _whole_chunks(run: RunSpec, duration: float) -> int:
    """Whole chunks of ``run.chunk * run.dt`` in ``duration`` (rounded, as ``granjax.ramp``)."""
    return int(round(duration / (run.chunk * run.dt)))


def _stack_params(ps: list) -> Params:
    """One ``Params`` for a batch of piles: every leaf a (C,) array, even one equal in every
    pile, so that every batch of C piles of a given N is one compiled program (the angles of a
    sweep, the parameter sets of Figs. 8-10 and the metastable states alike; a shared scalar
    leaf would make another pytree, hence another program). Each pile builds its own K from
    its own J inside the batch, once per window."""
    leaf = lambda name: np.array([float(getattr(p, name)) for p in ps])
    return Params(N=ps[0].N, **{n: leaf(n) for n in ("phi", "phi_s", "rho", "J")})


def _rows_per_call(run: RunSpec) -> int | None:
    """One pile per call with the ``lax.map`` layout (``sharding.over_devices``: one program of
    one pile serves every batch of the same N and settings), the whole block under vmap."""
    return 1 if run.batch_layout == "map" else None


def _stack_rows(trees: list):
    """Pytrees of one pile each (e.g. carries) as one pytree of (C, ...) numpy arrays."""
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def _batch_params(ps: list, n_pad: int, mesh):
    """The parameters of a batch of piles (``_stack_params``) padded to ``n_pad`` rows and
    placed on ``mesh``."""
    flat = jax.tree_util.tree_map(lambda x: jnp.asarray(x, default_dtype()), _stack_params(ps))
    return sharding.put(sharding.pad_rows(flat, n_pad), mesh)


def _batch_window(flat: Params, carry: Carry, j: int, rate: float, n_chunks: int,
                  run: RunSpec, mesh, C: int, params_of):
    """One window (``ramp.windows_batch``) of every pile of a batch over ``mesh``, one pile
    per call on CPU (``_rows_per_call``); raises ``SimulationError`` for the first of the
    ``C`` real piles that blew up or stalled (``params_of(i, records)``: pile i's parameters,
    for the message). Returns (carry, the records of the C piles as numpy)."""
    static, dyn = split_run(run)
    moving = steps_static(static)
    carry, rec = sharding.over_devices(
        lambda p, c, jj, rr, nn, d: ramp.windows_batch(p, c, jj, rr, nn, moving, d), mesh, flat,
        carry, jnp.asarray(j), jnp.asarray(rate, default_dtype()), jnp.asarray(n_chunks), dyn,
        rows_per_call=_rows_per_call(run))
    jax.block_until_ready(carry.e_prev)
    rec = {k: sharding.to_host(v)[:C] for k, v in rec.items()}
    bad, stalled, t = jax.tree_util.tree_map(lambda x: sharding.to_host(x)[:C],
                                             (carry.bad, carry.st.stalled, carry.st.t))
    for i in np.flatnonzero(bad | (stalled > 0))[:1]:
        one = SimpleNamespace(bad=bad[i:i + 1], st=SimpleNamespace(stalled=stalled[i:i + 1],
                                                                   t=t[i:i + 1]))
        raise_if_bad(one, 1, 1, params_of(i, rec), run, partial=True)
    return carry, rec


def steady_points(groups: list, run: RunSpec, bar: Progress | None = None, *, devices="auto",
                  rows: int | None = None) -> list[dict]:
    """``ramp.steady_point`` of every group at once: the ``run.replicas`` replicas of every
    group (a ``(params, carries)`` pair: one parameter set, scalar leaves in radians, and the
    replicas' states to continue from or ``None`` for fresh starts, replica r from
    ``fold_in(PRNGKey(seed), r)``) run as one batch, laid out as ``run.batching`` says and
    split over ``devices`` (``granjax.sharding``; ``"auto"``: every visible device). Every
    pile does the arithmetic of ``ramp.steady`` (a transient window, then ``run.batches``
    windows over ``run.t_average``, both in whole chunks), so its numbers are those of
    ``ramp.steady_point`` to rounding (bit for bit where the layout compiles them alike:
    ``docs/big_sweeps.md``). ``rows``: pad the batch to at least this many piles (copies of
    the last, thrown away), so that a batch that shrinks keeps its compiled shape.

    Returns:
        One dict per group, as ``ramp.steady_point`` returns (``carries``: the replicas' end
        states, numpy).
    Raises:
        ``SimulationError``: a pile blew up or stalled (naming its angle).
    """
    R = run.replicas
    n_tr, n_av = _whole_chunks(run, run.t_transient), _whole_chunks(run, run.t_average)
    if n_av == 0:
        raise ValueError(f"t_average = {run.t_average:g} holds no averaging window of whole "
                         f"chunks (chunk * dt = {run.chunk * run.dt:g})")
    B = max(1, min(run.batches, n_av))
    per = max(1, n_av // B)
    chains = [(p, r, None if carries is None else carries[r])
              for p, carries in groups for r in range(R)]
    C = len(chains)
    mesh = sharding.make_mesh(devices, max(C, rows or 0))
    n_pad = sharding.padded_size(max(C, rows or 0), mesh)
    carries = [ramp.start(p, run, r) if c is None else c for p, r, c in chains]
    carry = sharding.put(sharding.pad_rows(_stack_rows(carries), n_pad), mesh)
    flat = _batch_params([p for p, _, _ in chains], n_pad, mesh)
    recs, j = [], 0
    for w, n_chunks in enumerate(([n_tr] if n_tr else []) + [per] * B):
        carry, rec = _batch_window(flat, carry, j, 0.0, n_chunks, run, mesh, C,
                                   lambda i, rec: chains[i][0])
        j += n_chunks
        if bar is not None:
            bar.update(C * n_chunks * run.chunk)
        if w > 0 or not n_tr:
            recs.append(rec)
    ends = jax.tree_util.tree_map(lambda x: sharding.to_host(x)[:C], carry)
    W_ = {k: np.stack([r[k] for r in recs], axis=1) for k in recs[0]}  # (C, B, ...)
    out = []
    for g in range(len(groups)):
        rows_g = slice(g * R, (g + 1) * R)
        marks = np.concatenate([W_["x0"][rows_g, :1], W_["x1"][rows_g]], axis=1)  # (R, B + 1, N)
        last = (g + 1) * R - 1  # the last replica's records (as ramp.steady_point keeps them)
        durs = W_["t1"][last] - W_["t0"][last]
        stats = summarize(marks, durs)
        stats["held_snap"] = W_["held"][rows_g]
        stats["omega_snap"] = W_["omega"][rows_g]
        stats["hops_batches"] = W_["hops"][rows_g]
        stats["theta_end"] = W_["theta"][last, -1]
        stats["k_end"] = W_["k"][last, -1]
        stats["durations"] = durs
        stats["carries"] = [jax.tree_util.tree_map(lambda x, i=i: x[i], ends)
                            for i in range(g * R, (g + 1) * R)]
        out.append(stats)
    return out


def ramp_batch(params: Params, run: RunSpec, replicas, *, phi_from_deg: float,
               phi_to_deg: float, rate: float, window: float, t_prepare: float,
               devices="auto", checkpoint=None, resume: bool = False,
               progress: bool = False, label: str = "ramps") -> list:
    """``ramp.ramp`` of every replica in ``replicas`` at once: the same schedule for all
    (prepared at ``phi_from_deg`` for ``t_prepare``, then ``rate`` rad per time unit to
    ``phi_to_deg`` in windows of ``window`` time units), replica r from
    ``fold_in(PRNGKey(seed), r)``, run as one batch laid out as ``run.batching`` says and split
    over ``devices`` (``granjax.sharding``). Each pile does the arithmetic of ``ramp.ramp``
    (``ramp.run_window`` per window), so its result is that function's for the same replica
    (``tests/test_cores.py``). ``checkpoint``: a file rewritten after every window (the
    batch's state and records); ``resume`` continues from it to the numbers of an
    uninterrupted run. ``progress``, ``label``: a progress bar, as ``ramp.ramp``'s.

    Returns:
        list: one ``RampResult`` per replica (``wall_s``: the batch's).
    Raises:
        ``SimulationError``: a pile blew up or stalled; ``ValueError``: as ``ramp.check_ramp``.
    """
    replicas = [int(r) for r in replicas]
    rate_s, w_chunks, n_prep, n_win = ramp.check_ramp(
        params, run, phi_from_deg=phi_from_deg, phi_to_deg=phi_to_deg, rate=rate,
        window=window, t_prepare=t_prepare)
    t_start = time.perf_counter()
    T_c = run.chunk * run.dt
    p0 = params.replace(phi=math.radians(phi_from_deg))
    settings = ramp.ramp_settings(params, run, phi_from_deg=phi_from_deg,
                                  phi_to_deg=phi_to_deg, rate=rate_s, window_chunks=w_chunks,
                                  prepare_chunks=n_prep, replica=replicas)
    C = len(replicas)
    mesh = sharding.make_mesh(devices, C)
    n_pad = sharding.padded_size(C, mesh)
    host = _stack_rows([ramp.start(p0, run, r) for r in replicas])
    recs, j = [], 0
    if checkpoint is not None and resume and Path(checkpoint).exists():
        host, j, recs = ramp.load_state(Path(checkpoint), host, settings)
        host = jax.tree_util.tree_map(np.asarray, host)
    bar = Progress(C * (n_prep + n_win * w_chunks) * run.chunk, label, progress)
    bar.update(C * j * run.chunk)
    carry = sharding.put(sharding.pad_rows(host, n_pad), mesh)
    # the preparation at phi_from (phi0 = each pile's phi, rate 0), then the ramp: the line
    # phi0 + rate (j + 1/2) T_c through phi_from at the ramp's first chunk (as ramp.ramp)
    phi_ramp0 = math.radians(phi_from_deg) - rate_s * n_prep * T_c
    flat = {phi0: _batch_params([params.replace(phi=phi0)] * C, n_pad, mesh)
            for phi0 in (float(p0.phi), phi_ramp0)}
    plan = ([(float(p0.phi), 0.0, n_prep - j, False)] if j < n_prep else []) + \
        [(phi_ramp0, rate_s, w_chunks, True)] * (n_win - len(recs))
    try:
        for phi0, r, n_chunks, keep in plan:
            carry, rec = _batch_window(flat[phi0], carry, j, r, n_chunks, run, mesh, C,
                                       lambda i, rec: params.replace(phi=np.float64(rec["phi"][i])))
            j += n_chunks
            if keep:
                recs.append(rec)
            bar.update(C * n_chunks * run.chunk)
            if checkpoint is not None:
                ramp.save_state(Path(checkpoint), jax.tree_util.tree_map(
                    lambda x: sharding.to_host(x)[:C], carry), j, recs, settings)
    finally:
        bar.close()
    R = {k: np.stack([rc[k] for rc in recs], axis=1) for k in recs[0]}  # (C, W, ...)
    wall = time.perf_counter() - t_start
    return [ramp.ramp_result({k: v[i] for k, v in R.items()}, rate=rate_s,
                             window=w_chunks * T_c, t_prepare=n_prep * T_c, wall_s=wall)
            for i in range(C)]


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
