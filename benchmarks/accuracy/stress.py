"""Stress suite: the integrator at the edges of its parameter space, each case with a verdict.

    python -m benchmarks stress [--quick] [--cases J,rho,...] [--long-t 1e5]

Every case runs through the user's edge (``granjax.simulate``, which validates the input,
checks dt against ``dt_stability_limit`` and raises ``SimulationError`` on a blow-up or a
stall) unless it says otherwise, and is judged by invariants that need no reference:

* finite numbers, or a clear error (``ValueError`` naming the parameter, ``SimulationError``);
* the energy budget E_start - E_end = dissipated (``budget``: its error relative to the
  dissipated energy) and no energy rise between checks (``max_energy_rise``);
* the wrapped angles inside [-phi_s, phi_s] and the hop counts k exact integers;
* rest stays bit-exactly at rest below phi_s, flows above.

Cases (names for ``--cases``): ``J`` (J = 0, 2), ``rho`` (0.01, 10), ``phi`` (phi near 0, near
phi_s from rest, at and above phi_s), ``phi_s`` (10 to 80 deg), ``bigN`` (N up to 1000),
``long`` (runs up to ``long_t`` time units: wrapped angles, round-off of the energy budget,
resident memory at several lengths), ``float32`` (statistics in float32 against float64),
``dt`` (dt at and beyond the stability limit). Writes ``stress.md`` (the table) and
``stress.json``. Angles in degrees, times in (d/g)^1/2.
"""

from __future__ import annotations

import math
import resource
import time
import traceback

import jax
import numpy as np

from granjax import SimulationError, internal, run_pile, simulate
from granjax.params import Params, RunSpec, dt_stability_limit

from ..common import environment, fmt, log, write_outputs

BUDGET_TOL = 1e-5  # energy budget error / dissipated energy
RISE_TOL = 1e-8  # largest energy rise between checks, energy units (per replica, summed)
ALL_CASES = ["J", "rho", "phi", "phi_s", "bigN", "long", "float32", "dt"]
FULL = dict(cases=",".join(ALL_CASES), N=50, replicas=2, t_transient=100.0, t_average=200.0,
            big_N=[200, 1000], big_t=[5.0, 0.5], long_N=5, long_t=1e5, long_steps=3,
            long_replicas=1, long_batches=10, long_subprocess=True, rest=True, extra=True,
            f32=dict(N=20, phi=24.0, replicas=4, t_transient=200.0, t_average=400.0))
# quick: N = 1, one replica, random starts, stickslip everywhere, so that one compilation of
# simulate's program serves every case (and workprec's quick stats); the rest-start cases,
# the naive rows and run_pile (one compilation each) only in the full run
QUICK = dict(cases="J,rho,phi,phi_s,long,dt", N=1, replicas=1, t_transient=1.0, t_average=2.0,
             big_N=[], big_t=[], long_N=1, long_t=20.0, long_steps=2,
             long_replicas=1, long_batches=2, long_subprocess=False, rest=False, extra=False,
             f32=dict(N=1, phi=24.0, replicas=2, t_transient=1.0, t_average=2.0))


def rss_mb() -> dict:
    """Resident set size now and its peak (VmRSS, VmHWM of /proc/self/status), MiB."""
    out = {}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(("VmRSS", "VmHWM")):
                    k, v = line.split(":")
                    out[k] = float(v.split()[0]) / 1024.0
    except OSError:
        out["VmHWM"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return dict(rss_mb=out.get("VmRSS"), peak_mb=out.get("VmHWM"))


def _invariants(res) -> dict:
    """What every flowing case is judged by (sums over replicas)."""
    raw, j = res.raw, res.to_json()
    th = np.asarray(raw["theta"])
    phi_s = math.radians(res.params["phi_s"])
    k = np.asarray(raw["k1"])
    D = float(np.sum(raw["dissipated"]))
    e0, e1 = float(np.sum(raw["energy_start"])), float(np.sum(raw["energy_end"]))
    budget_abs = abs(e0 - e1 - D)
    return dict(finite=bool(np.all(np.isfinite(th)) and np.all(np.isfinite(raw["omega"]))),
                theta_in_cell=bool(np.all(np.abs(th) <= phi_s * (1 + 1e-12))),
                max_abs_theta_over_phi_s=float(np.max(np.abs(th)) / phi_s),
                k_integer=bool(np.all(k == np.round(k))),
                dissipated=D, budget_abs=budget_abs, budget_rel=budget_abs / D if D > 0 else budget_abs,
                max_energy_rise=float(j["max_energy_rise"]),
                H_b=j["H_b"], Gamma_s=j["Gamma_s"], v_surface=float(res["v_mean"][-1]),
                hops=int(np.sum(np.asarray(raw["k1"]) - np.asarray(raw["k0"]))),
                held_end=int(np.sum(raw["held"])), sub_steps=j["sub_steps"], wall_s=res.wall_s)


def _flow_verdict(inv: dict) -> tuple[str, str]:
    bad = []
    if not inv["finite"]:
        bad.append("non-finite state returned")
    if not inv["theta_in_cell"]:
        bad.append(f"|theta| = {inv['max_abs_theta_over_phi_s']:.6g} phi_s outside the cell")
    if not inv["k_integer"]:
        bad.append("k not integer")
    if inv["budget_rel"] > BUDGET_TOL:
        bad.append(f"energy budget off by {inv['budget_rel']:.1e} of the dissipated energy")
    if inv["max_energy_rise"] > RISE_TOL:
        bad.append(f"energy rose by {inv['max_energy_rise']:.1e}")
    return ("fail", "; ".join(bad)) if bad else ("pass", "")


def _try(params, run, **kw):
    """simulate, returning (Result or None, error type name, message)."""
    try:
        return simulate(params, run, progress=False, **kw), None, None
    except (ValueError, SimulationError) as e:
        return None, type(e).__name__, str(e)


def _row(case, what, numbers, verdict, note=""):
    log(f"  stress {case}: {verdict} {note} {what}")
    return dict(case=case, what=what, numbers=numbers, verdict=verdict, note=note)


def _flow_case(case, what, params, run, expect_error=None):
    res, et, msg = _try(params, run)
    lim = dt_stability_limit(params, run.omega0)
    if res is None:
        if expect_error and et == expect_error:
            return _row(case, what, dict(error=et, message=msg, dt_limit=lim), "pass",
                        f"refused loudly as expected ({et})")
        return _row(case, what, dict(error=et, message=msg, dt_limit=lim), "explained" if et else "fail",
                    f"{et}: {msg}")
    inv = _invariants(res)
    inv["dt_limit"] = lim
    v, note = _flow_verdict(inv)
    if expect_error:
        v, note = "fail", f"expected {expect_error}, got a result"
    elif v == "fail" and note.startswith("energy budget") and ";" not in note:
        # only the budget is off: is it the step's truncation error? Halve dt and look again
        half = _try(params, RunSpec(**{**{f: getattr(run, f) for f in run.__dataclass_fields__},
                                       "dt": run.dt / 2}))[0]
        if half is not None:
            inv2 = _invariants(half)
            inv["budget_rel_half_dt"] = inv2["budget_rel"]
            ratio = inv["budget_rel"] / max(inv2["budget_rel"], 1e-300)
            inv["budget_ratio_half_dt"] = ratio
            v2, note2 = _flow_verdict(inv2)
            only_budget = v2 == "pass" or (note2.startswith("energy budget") and ";" not in note2)
            if ratio >= 6.0 and only_budget:  # shrinks like dt^2.6 or faster: truncation error
                v, note = "explained", (f"{note} at dt = {run.dt:g} (close to the stability limit); "
                                        f"{inv2['budget_rel']:.1e} at dt/2 (x{ratio:.0f} smaller: the "
                                        "integration error of the step, not a bug)")
            else:
                note += f"; at dt/2: {inv2['budget_rel']:.1e} (ratio {ratio:.1f})"
    return _row(case, what, inv, v, note)


def _run(cfg, **kw) -> RunSpec:
    base = dict(t_transient=cfg["t_transient"], t_average=cfg["t_average"], replicas=cfg["replicas"])
    base.update(kw)
    return RunSpec(**base)


def _dt_for(params, dt=0.01, frac=0.9):
    """dt, or frac x the stability limit when dt is above it."""
    lim = dt_stability_limit(params, RunSpec().omega0)
    return dt if dt <= lim else float(f"{frac * lim:.3g}")


# ------------------------------------------------------------------ cases

def case_J(cfg):
    rows = []
    for J in (0.0, 2.0):
        p = Params.from_degrees(N=cfg["N"], phi=24.0, J=J)
        lim = dt_stability_limit(p, 1.0)
        if lim < 0.01:  # the default dt is refused: say so, then run at a stable dt
            rows.append(_flow_case(f"J = {J:g}, default dt", f"N = {cfg['N']}, phi = 24, dt = 0.01 "
                                   f"(limit {lim:.3g})", p, _run(cfg, dt=0.01), expect_error="ValueError"))
        dt = _dt_for(p)
        rows.append(_flow_case(f"J = {J:g}", f"N = {cfg['N']}, phi = 24, dt = {dt:g}, {cfg['replicas']} "
                               f"replicas x ({cfg['t_transient']:g} + {cfg['t_average']:g}) t.u.",
                               p, _run(cfg, dt=dt)))
    return rows


def case_rho(cfg):
    rows = []
    for rho in (0.01, 10.0):
        p = Params.from_degrees(N=cfg["N"], phi=24.0, rho=rho)
        dt = _dt_for(p)
        rows.append(_flow_case(f"rho = {rho:g}", f"N = {cfg['N']}, phi = 24, dt = {dt:g} (limit "
                               f"{dt_stability_limit(p, 1.0):.3g}), {cfg['replicas']} replicas x "
                               f"({cfg['t_transient']:g} + {cfg['t_average']:g}) t.u.", p, _run(cfg, dt=dt)))
    return rows


def _rest_case(case, N, phi, T, expect_flow):
    p = Params.from_degrees(N=N, phi=phi)
    run = RunSpec(dt=_dt_for(p), t_transient=0.0, t_average=T, start="rest", batches=1)
    res, et, msg = _try(p, run)
    what = f"N = {N}, phi = {phi:.10g} deg, start at rest, {T:g} t.u., dt = {run.dt:g}"
    if res is None:
        return _row(case, what, dict(error=et, message=msg), "fail", f"{et}: {msg}")
    inv = _invariants(res)
    raw = res.raw
    inv["energy_change"] = float(np.sum(raw["energy_end"]) - np.sum(raw["energy_start"]))
    inv["omega_max"] = float(np.max(np.abs(raw["omega"])))
    v, note = _flow_verdict(inv)
    if expect_flow and not (inv["omega_max"] > 0 and inv["energy_change"] < 0 and inv["held_end"] < N):
        v, note = "fail", "did not start to move above phi_s"
    elif expect_flow and v == "pass":
        note = f"released and moving ({inv['hops']} hops in {T:g} t.u.)"
    if not expect_flow and (inv["hops"] != 0 or inv["energy_change"] != 0.0 or inv["omega_max"] != 0.0):
        v, note = "fail", "a pile at rest below phi_s moved"
    if not expect_flow and v == "pass":
        note = "bit-exactly at rest"
    return _row(case, what, inv, v, note)


def case_phi(cfg):
    N, rows = cfg["N"], []
    for phi in (0.0, 0.1):  # a random start must come to rest
        p = Params.from_degrees(N=N, phi=phi)
        run = _run(cfg, dt=_dt_for(p))
        res, et, msg = _try(p, run)
        what = (f"N = {N}, phi = {phi:g} deg, random start, {cfg['replicas']} replicas x "
                f"({cfg['t_transient']:g} + {cfg['t_average']:g}) t.u.")
        if res is None:
            rows.append(_row(f"phi = {phi:g}", what, dict(error=et, message=msg), "fail", msg))
            continue
        inv = _invariants(res)
        v, note = _flow_verdict(inv)
        stopped = inv["held_end"] == N * cfg["replicas"]
        inv["all_held_at_end"] = stopped
        if v == "pass" and not stopped:
            v, note = "explained", "not every layer held at the end (still decelerating)"
        elif v == "pass":
            note = "every layer came to rest"
        rows.append(_row(f"phi = {phi:g}", what, inv, v, note))
    if not cfg["rest"]:
        return rows
    T = 10.0
    for phi in (39.9, 40.0 - 1e-6):
        rows.append(_rest_case(f"phi = {phi:.7g} (below phi_s)", N, phi, T, expect_flow=False))
    rows.append(_rest_case("phi = 40 = phi_s", N, 40.0, T, expect_flow=False))
    for phi in (40.1, 45.0):
        rows.append(_rest_case(f"phi = {phi:g} (above phi_s)", N, phi, T, expect_flow=True))
    return rows


def case_phi_s(cfg):
    rows = []
    N = min(cfg["N"], 20)
    for phi_s in (10.0, 20.0, 40.0, 60.0, 80.0):
        phi = 0.6 * phi_s
        p = Params.from_degrees(N=N, phi=phi, phi_s=phi_s)
        dt = _dt_for(p)
        rows.append(_flow_case(f"phi_s = {phi_s:g}", f"N = {N}, phi = {phi:g} deg (0.6 phi_s), dt = {dt:g}, "
                               f"{cfg['replicas']} replicas x ({cfg['t_transient']:g} + {cfg['t_average']:g}) t.u.",
                               p, _run(cfg, dt=dt)))
    return rows


def case_bigN(cfg):
    rows = []
    for N, T in zip(cfg["big_N"], cfg["big_t"]):
        p = Params.from_degrees(N=N, phi=24.0)
        dt = _dt_for(p)
        m0 = rss_mb()
        row = _flow_case(f"N = {N}", f"phi = 24, one replica, random start, {T:g} t.u. (no transient), "
                         f"dt = {dt:g} (0.9 x limit {dt_stability_limit(p, 1.0):.3g})", p,
                         RunSpec(dt=dt, t_transient=0.0, t_average=T, batches=1))
        m1 = rss_mb()
        row["numbers"].update(rss_before_mb=m0["rss_mb"], rss_after_mb=m1["rss_mb"], peak_mb=m1["peak_mb"],
                              wall_per_t_s=row["numbers"].get("wall_s", float("nan")) / T)
        rows.append(row)
    return rows


def _long_runs(cfg, lengths):
    """The long runs themselves (see ``case_long``): a list of per-length numbers."""
    N = cfg["long_N"]
    p = Params.from_degrees(N=N, phi=24.0)
    out = []
    R, B = cfg["long_replicas"], cfg["long_batches"]
    simulate(p, RunSpec(dt=0.01, t_transient=0.0, t_average=1.0, batches=B, replicas=R),
             progress=False)  # compile
    for T in lengths:
        run = RunSpec(dt=0.01, t_transient=0.0, t_average=T, batches=B, replicas=R)
        m0 = rss_mb()
        res, et, msg = _try(p, run)
        m1 = rss_mb()
        if res is None:
            out.append(dict(T=T, error=et, message=msg))
            continue
        inv = _invariants(res)
        inv.update(T=T, rss_before_mb=m0["rss_mb"], rss_after_mb=m1["rss_mb"], peak_mb=m1["peak_mb"],
                   budget_rel_per_t=inv["budget_rel"] / T, wall_per_t_s=res.wall_s / T,
                   max_k=float(np.max(np.abs(res.raw["k1"]))))
        out.append(inv)
        log(f"    long T = {T:g}: budget rel {inv['budget_rel']:.2e}, peak RSS {m1['peak_mb']:.1f} MiB, "
            f"wall {res.wall_s:.1f} s")
    return out


def long_child() -> None:
    """Entry of the subprocess of ``case_long``: config JSON on stdin, numbers JSON on stdout."""
    import json
    import sys
    jax.config.update("jax_enable_x64", True)
    cfg, lengths = json.loads(sys.stdin.read())
    from granjax.provenance import jsonable
    print("@@JSON@@" + json.dumps(jsonable(_long_runs(cfg, lengths))))


def case_long(cfg):
    """Runs of growing length (one compilation: lengths are traced), in a fresh process in
    the full suite so that its peak resident memory is the long runs' own: the peak after
    each length must not grow with the length; the wrapped angles stay in their cell; the
    energy budget's round-off stays small."""
    N, Tmax, k = cfg["long_N"], cfg["long_t"], cfg["long_steps"]
    lengths = [Tmax / 10 ** (k - 1 - i) for i in range(k)]
    R = cfg["long_replicas"]
    if cfg.get("long_subprocess"):
        import json
        import subprocess
        import sys
        from pathlib import Path
        root = Path(__file__).resolve().parents[2]
        proc = subprocess.run([sys.executable, "-c", "from benchmarks.accuracy.stress import long_child; long_child()"],
                              input=json.dumps([cfg, lengths]), capture_output=True, text=True, cwd=root,
                              env={**__import__("os").environ, "PYTHONPATH": str(root)})
        line = [x for x in proc.stdout.splitlines() if x.startswith("@@JSON@@")]
        if proc.returncode != 0 or not line:
            return [_row("long runs", "subprocess", dict(error="crash", message=proc.stderr[-2000:]), "fail",
                         f"subprocess exited with {proc.returncode}")]
        out = json.loads(line[0][len("@@JSON@@"):])
    else:
        out = _long_runs(cfg, lengths)
    ok = [o for o in out if "error" not in o]
    bad = [o for o in out if "error" in o]
    numbers = dict(N=N, lengths=lengths, runs=out)
    if bad:
        return [_row("long runs", f"N = {N}, phi = 24, dt = 0.01", numbers, "fail", bad[0]["message"])]
    peaks = [o["peak_mb"] for o in ok]
    growth = peaks[-1] - peaks[0] if None not in peaks else float("nan")
    numbers["peak_growth_mb"] = growth
    verdicts = [_flow_verdict(o) for o in ok]
    v = "pass"
    notes = [n for vv, n in verdicts if vv != "pass"]
    if notes:
        v = "fail"
    if np.isfinite(growth) and growth > 20.0:
        v, notes = "fail", notes + [f"peak RSS grew by {growth:.1f} MiB"]
    note = "; ".join(notes) or (f"peak RSS {peaks[0]:.0f} -> {peaks[-1]:.0f} MiB from {lengths[0]:g} to "
                                f"{lengths[-1]:g} t.u.; budget error {ok[0]['budget_rel']:.1e} -> "
                                f"{ok[-1]['budget_rel']:.1e} of the dissipated energy")
    return [_row("long runs", f"N = {N}, phi = 24, dt = 0.01, {R} replica(s), lengths "
                 + ", ".join(f"{T:g}" for T in lengths) + " t.u. in one"
                 + (" fresh" if cfg.get("long_subprocess") else "") + " process", numbers, v, note)]


def _stats_of(res):
    s = res.stats
    return dict(H_b=s["H_b"], H_b_err=s["H_b_err"], Gamma_s=s["Gamma_s"], Gamma_s_err=s["Gamma_s_err"],
                v_surface=float(s["v_mean"][-1]), v_surface_err=float(s["v_mean_err"][-1]),
                sub_steps=res.to_json()["sub_steps"], wall_s=res.wall_s)


def case_float32(cfg):
    c = cfg["f32"]
    p = Params.from_degrees(N=c["N"], phi=c["phi"])
    run = RunSpec(dt=0.01, t_transient=c["t_transient"], t_average=c["t_average"], replicas=c["replicas"])
    what = (f"N = {c['N']}, phi = {c['phi']:g}, dt = 0.01, {c['replicas']} replicas x "
            f"({c['t_transient']:g} + {c['t_average']:g}) t.u., the same seeds, float32 vs float64")
    r64 = _stats_of(simulate(p, run, progress=False))
    prev = bool(jax.config.jax_enable_x64)
    try:
        jax.config.update("jax_enable_x64", False)
        import warnings
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r"granjax is running in float32")
            p32 = Params.from_degrees(N=c["N"], phi=c["phi"])
            res, et, msg = _try(p32, run)
        r32 = _stats_of(res) if res is not None else dict(error=et, message=msg)
    finally:
        jax.config.update("jax_enable_x64", prev)
    numbers = dict(float64=r64, float32=r32)
    if "error" in r32:
        return [_row("float32", what, numbers, "explained", f"float32 run refused/failed: {r32['error']}: "
                     f"{r32['message']}")]
    zs = {}
    for q in ("H_b", "Gamma_s", "v_surface"):
        e = math.hypot(r64[q + "_err"], r32[q + "_err"])
        zs[q] = abs(r64[q] - r32[q]) / e if e > 0 else float("nan")
        numbers[f"rel_diff_{q}"] = abs(r64[q] - r32[q]) / abs(r64[q]) if r64[q] else float("nan")
    numbers["z"] = zs
    worst = max(zs.values())
    v = "pass" if worst <= 3 else "fail"
    return [_row("float32", what, numbers, v, f"largest z = {worst:.2f} (statistics move by "
                 + ", ".join(f"{q} {numbers['rel_diff_' + q]:.1%}" for q in zs) + ")")]


def case_dt(cfg):
    N = cfg["N"]
    p = Params.from_degrees(N=N, phi=24.0)
    lim = dt_stability_limit(p, 1.0)
    rows = []
    T = dict(t_transient=cfg["t_transient"], t_average=cfg["t_average"], replicas=cfg["replicas"])
    rows.append(_flow_case("dt = limit", f"N = {N}, phi = 24, dt = {lim:.6g} (the limit itself), "
                           "simulate", p, RunSpec(dt=lim, **T)))
    rows.append(_flow_case("dt = 1.01 x limit", f"N = {N}, dt = {1.01 * lim:.4g}, simulate", p,
                           RunSpec(dt=1.01 * lim, **T), expect_error="ValueError"))
    # past the check (run_batch is what simulate calls after it): a blow-up must be raised
    for fac in (1.5, 3.0, 10.0):
        for method in (("stickslip", "naive") if cfg["extra"] else ("stickslip",)):
            run = RunSpec(dt=fac * lim, method=method, replicas=cfg["replicas"],  # >= 50 steps
                          t_transient=max(cfg["t_transient"], 50 * fac * lim),
                          t_average=max(cfg["t_average"], 50 * fac * lim))
            what = f"N = {N}, dt = {fac:g} x limit = {fac * lim:.4g}, {method}, run_batch (no dt check)"
            try:
                raw, _, _ = internal.run_batch(p, run, progress=False)
                th = np.asarray(raw["theta"])
                fin = bool(np.all(np.isfinite(th)))
                rows.append(_row(f"dt = {fac:g} x limit, {method}", what, dict(finite=fin, dt_limit=lim),
                                 "explained" if fin else "fail",
                                 "ran to the end with finite numbers (the limit is an estimate)" if fin
                                 else "returned non-finite numbers without an error"))
            except SimulationError as e:
                rows.append(_row(f"dt = {fac:g} x limit, {method}", what,
                                 dict(error="SimulationError", message=str(e), dt_limit=lim), "pass",
                                 "failed loudly (SimulationError)"))
    if not cfg["extra"]:
        return rows
    # the traceable API returns flags instead of raising: every non-finite run must be flagged
    run = RunSpec(dt=10 * lim, t_transient=0.0, t_average=50 * 10 * lim, batches=1)
    out = jax.jit(lambda k: run_pile(p, k, run))(jax.random.PRNGKey(0))
    fin = bool(np.all(np.isfinite(np.asarray(out["theta"]))))
    flagged = bool(out["bad"])
    rows.append(_row("dt = 10 x limit, run_pile", f"N = {N}, traceable run_pile (no exceptions by design)",
                     dict(finite=fin, bad_flag=flagged), "pass" if (flagged or fin) else "fail",
                     "non-finite state flagged bad = True" if flagged else
                     ("finite" if fin else "non-finite state NOT flagged")))
    return rows


CASES = dict(J=case_J, rho=case_rho, phi=case_phi, phi_s=case_phi_s, bigN=case_bigN, long=case_long,
             float32=case_float32, dt=case_dt)


def run(quick: bool, out: str, overrides: dict | None = None) -> dict:
    cfg = dict(QUICK if quick else FULL)
    ov = {k: v for k, v in (overrides or {}).items() if v is not None}
    cfg.update(ov)
    cases = [c.strip() for c in cfg["cases"].split(",") if c.strip()]
    bad = set(cases) - set(CASES)
    if bad:
        raise ValueError(f"cases = {sorted(bad)}: must be among {', '.join(CASES)}")
    env = environment()
    name = "stress_quick" if quick else "stress"
    log(f"stress: {cfg}")
    rows = []
    for i, c in enumerate(cases):
        t0 = time.perf_counter()
        try:
            new = CASES[c](cfg)
        except Exception as e:  # a crash is a result too: record it, go on
            new = [_row(c, "crashed", dict(traceback=traceback.format_exc()), "fail",
                        f"{type(e).__name__}: {e}")]
        for r in new:
            r["group"] = c
            r["case_wall_s"] = time.perf_counter() - t0
        rows += new
        write_outputs(out, name, env, dict(config=cfg, partial=i < len(cases) - 1, rows=rows,
                                           budget_tol=BUDGET_TOL, rise_tol=RISE_TOL),
                      _markdown(cfg, rows, quick, partial=i < len(cases) - 1))
    log(f"stress: wrote {out}/{name}.md and .json")
    return dict(config=cfg, rows=rows)


_KEYS = [("H_b", ".3g"), ("Gamma_s", ".3g"), ("v_surface", ".3g"), ("hops", "d"), ("held_end", "d"),
         ("budget_rel", ".1e"), ("budget_rel_half_dt", ".1e"), ("max_energy_rise", ".1e"), ("energy_change", ".1e"),
         ("max_abs_theta_over_phi_s", ".6f"), ("dt_limit", ".4g"), ("wall_s", ".1f"),
         ("peak_mb", ".0f"), ("wall_per_t_s", ".3g")]


def _numbers(n: dict) -> str:
    if "error" in n and "message" in n:
        return f"{n['error']}: \"{n['message']}\""
    if "runs" in n:  # long runs
        parts = []
        for o in n["runs"]:
            if "error" in o:
                parts.append(f"T = {o['T']:g}: {o['error']}")
                continue
            parts.append(f"T = {o['T']:g}: budget {o['budget_rel']:.1e}, rise {o['max_energy_rise']:.1e}, "
                         f"max abs(theta)/phi_s {o['max_abs_theta_over_phi_s']:.6f}, max k {o['max_k']:.0f}, "
                         f"peak RSS {fmt(o['peak_mb'], '.0f')} MiB, RSS after {fmt(o['rss_after_mb'], '.0f')} MiB, hops {o['hops']}, wall {o['wall_s']:.1f} s, "
                         f"v_surface {o['v_surface']:.4g}")
        return "; ".join(parts)
    if "float32" in n:
        a, b = n["float64"], n["float32"]
        if "error" in b:
            return f"float32: {b['error']}"
        return "; ".join(f"{q}: {a[q]:.4g} +- {fmt(a[q + '_err'], '.2g')} (f64) vs {b[q]:.4g} +- "
                         f"{fmt(b[q + '_err'], '.2g')} (f32), z = {n['z'][q]:.2f}"
                         for q in ("H_b", "Gamma_s", "v_surface"))
    out = []
    for k, spec in _KEYS:
        if k in n and n[k] is not None:
            v = n[k]
            out.append(f"{k} {format(v, spec) if isinstance(v, (int, float)) and not isinstance(v, bool) else v}")
    for k in ("finite", "bad_flag", "all_held_at_end"):
        if k in n:
            out.append(f"{k} {n[k]}")
    return ", ".join(out)


def _markdown(cfg, rows, quick, partial) -> str:
    L = [f"# Stress suite{' (quick smoke run: not a measurement)' if quick else ''}"
         f"{' (partial: still running)' if partial else ''}", "", "@@ENV@@", "",
         "Reference case (rho = 1, phi_s = 40 deg, J = 0.5) unless the case changes it; stickslip, "
         "RunSpec defaults; float64 unless stated. Invariants (no reference needed): finite state; "
         f"energy budget E_start - E_end = dissipated to {BUDGET_TOL:g} of the dissipated energy "
         f"(`budget`); no energy rise above {RISE_TOL:g} between checks (`max_energy_rise`); "
         "abs(theta) <= phi_s; k integer; rest stays bit-exactly at rest below phi_s; input beyond the "
         "stability limit refused with a `ValueError` naming dt, blow-ups raised as `SimulationError`. "
         "Verdict `explained`: not a pass of the invariant, but the behaviour is the documented one "
         "(see the note).", "",
         "| case | what was run | numbers | verdict | note |", "|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['case']} | {r['what']} | {_numbers(r['numbers'])} | **{r['verdict']}** | {r['note']} |")
    L += ["", f"Raw numbers: `{'stress_quick' if quick else 'stress'}.json`.", ""]
    return "\n".join(L)
