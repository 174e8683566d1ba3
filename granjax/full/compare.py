"""The full model (Eqs. (3)-(6), ``granjax.full``) against the simplified Eq. (7).

    python -m granjax.full.compare --quick --out DIR      # N = 10 only: 23 s (2 cores, load 1.3)
    python -m granjax.full.compare --out DIR               # N = 10, 20, 50: 22 min (load 6-10)

Writes DIR/full_compare/ (full_compare.png, data.npz, data.csv, meta.json: the figure
``full_compare`` of ``granjax reproduce``, written by ``granjax.figdata`` and drawn by
``granjax.plots``) and DIR/compare_full.json (the numbers, with the simulated N = 1 check).

N = 1 is exact on both sides (quadratures: ``granjax.full.one_grain_full_mean_velocity`` and
``granjax.exact.one_grain_mean_velocity``), checked against a simulation of the full model.
For N > 1 both models follow the same descending staircase in angle (the protocol of
``granjax reproduce``): each replica starts randomly at the largest angle (the same random
start for both models), each lower angle continues from the previous end state, then a
transient and an average in batches; standard errors from the replicas. The simplified model
runs at the paper's reference rho = 1 and at its estimate rho = sin^2(phi_s)/phi_s.

phi_d (N > 1): bracketed by the lowest angle from which every larger angle of the staircase
still flows (at least half the replicas: the top grain moved by >= 2 grains in the last batch)
and the grid angle below it. phi_half: the angle where H_b reaches N / 2 (our operational
phi_c: the run-away of the flow depth), with its spread from H_b -+ its standard error.
phi_c of the fit H_b = alpha sin(phi) / sin(phi_c - phi) (``granjax.fits``: the corrected form of
the paper's Figs. 9-10; the printed sin(phi - phi_c) is a misprint) over the flowing,
unsaturated angles (``granjax.fits.fit_set``).

This module is a study below ``granjax reproduce``: it reaches the full model through the
``granjax.full`` namespace and never imports ``granjax.reproduce`` (which imports it).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from .. import checkpoint as ck
from .. import drivers, exact, figdata, full, ramp
from ..fits import fit_set
from ..params import Params, RunSpec
from ..provenance import jsonable, provenance

__all__ = ["TITLE", "compare", "plan", "figure_data", "one_grain_table", "compare_piles",
           "staircase", "pile_numbers", "renumber", "phi_d_bracket", "half_depth_angle",
           "half_depth_with_error", "spec_mode", "main"]

TITLE = ("Full model (Eqs. 3-6) vs Eq. (7): one grain, then H_b, phi_d, phi_c and profiles "
         "along the same descending staircase")
"""The title of the figure ``full_compare`` (also ``granjax.reproduce.TITLES["full_compare"]``)."""


def _rho_fit_velocity(v_target, phi, phi_s, J):
    """rho of Eq. (7) (N = 1) giving the mean velocity v_target at phi; NaN if none."""
    from scipy.optimize import brentq

    if not np.isfinite(v_target):
        return float("nan")
    grid = np.geomspace(0.02, 20.0, 80)
    vals = np.array([float(exact.one_grain_mean_velocity(phi, phi_s, r, J)) for r in grid])
    d = np.where(np.isfinite(vals), vals - v_target, np.nan)
    for i in range(grid.size - 1):
        if np.isfinite(d[i]) and np.isfinite(d[i + 1]) and d[i] * d[i + 1] <= 0:
            f = lambda r: float(exact.one_grain_mean_velocity(phi, phi_s, r, J)) - v_target
            return brentq(f, grid[i], grid[i + 1], xtol=1e-14)
    return float("nan")


def one_grain_table(phi_s, J, phis_deg):
    """N = 1, exact: full-model mean velocity, Eq. (7) at rho = 1 and rho = sin^2/phi_s,
    the rho of Eq. (7) that matches the velocity at each angle, and both thresholds.

    Args:
        phi_s: static friction angle (rad).
        J: moment of inertia of a grain (m d^2, as ``granjax.Params.J``).
        phis_deg: incline angles (deg), (A,).

    Returns:
        dict: per angle (A,): phi_deg, v_full, v_rho1, v_rho_paper (mean velocities,
        (g d)^1/2), rho_fit_velocity (NaN where no rho matches); scalars: rho_paper
        (sin^2(phi_s)/phi_s), restitution, phi_d_full_deg, phi_d_rho1_deg,
        phi_d_rho_paper_deg (thresholds, deg), rho_fit_phi_d (the rho of Eq. (7) with the
        full model's threshold).
    """
    from scipy.optimize import brentq

    rho_paper = math.sin(phi_s) ** 2 / phi_s
    phis = np.radians(np.asarray(phis_deg, float))
    v_full = np.array([full.one_grain_full_mean_velocity(p, phi_s, J) for p in phis])
    v_1 = np.array([float(exact.one_grain_mean_velocity(p, phi_s, 1.0, J)) for p in phis])
    v_p = np.array([float(exact.one_grain_mean_velocity(p, phi_s, rho_paper, J)) for p in phis])
    rho_v = np.array([_rho_fit_velocity(v, p, phi_s, J) for v, p in zip(v_full, phis)])
    phi_d_full = full.one_grain_full_threshold(phi_s, J)
    phi_d_1 = float(exact.one_grain_threshold(phi_s, 1.0, J))
    phi_d_p = float(exact.one_grain_threshold(phi_s, rho_paper, J))
    f = lambda r: float(exact.one_grain_threshold(phi_s, r, J)) - phi_d_full
    rho_d = brentq(f, 0.05, 50.0, xtol=1e-14)
    return dict(phi_deg=np.asarray(phis_deg, float), v_full=v_full, v_rho1=v_1,
                v_rho_paper=v_p, rho_fit_velocity=rho_v, rho_paper=rho_paper,
                restitution=full.restitution(phi_s, J),
                phi_d_full_deg=math.degrees(phi_d_full), phi_d_rho1_deg=math.degrees(phi_d_1),
                phi_d_rho_paper_deg=math.degrees(phi_d_p), rho_fit_phi_d=rho_d)


def half_depth_angle(phis_deg, H, N):
    """The angle where H_b first reaches N / 2 going up the grid (linear interpolation): where
    the flow depth runs away towards the whole pile.

    Args:
        phis_deg: angles (deg), (A,), any order.
        H: flow depths (d), (A,).
        N: number of layers.

    Returns:
        float | None: the angle (deg), None if the grid does not bracket it.
    """
    phis, H = np.asarray(phis_deg, float), np.asarray(H, float)
    o = np.argsort(phis)
    phis, H = phis[o], H[o]
    above = np.nonzero(H >= 0.5 * N)[0]
    if above.size == 0 or above[0] == 0:
        return None
    i = int(above[0])
    return float(phis[i - 1] + (0.5 * N - H[i - 1]) / (H[i] - H[i - 1]) * (phis[i] - phis[i - 1]))


def plan(quick: bool) -> dict:
    """Settings of the comparison (angles in deg, times in time units).

    Args:
        quick: N = 10 only, short (a smoke test, seconds of simulation); else N = 10, 20, 50.

    Returns:
        dict: dt, energy_tol, ``one_grain`` (lo, hi, step) of the exact N = 1 tables (deg),
        ``one_grain_sim`` (the simulated N = 1 check of the standalone ``compare`` only:
        phis, t), ``piles`` ({N: dict(phis, t_transient, t_average, replicas, batches)}: the
        descending staircase, the same for the full model and Eq. (7)), profile_phis (deg).
    """
    if quick:
        return dict(dt=0.01, energy_tol=1e-10, one_grain=(16.0, 60.0, 4.0),
                    one_grain_sim=dict(phis=[20.0, 30.0, 45.0], t=200.0),
                    piles={10: dict(phis=[14.0, 18.0, 22.0, 26.0, 30.0], t_transient=30.0,
                                    t_average=30.0, replicas=2, batches=2)},
                    profile_phis=[18.0, 22.0, 30.0])
    grid = [14.0, 16.0, 18.0, 20.0, 22.0, 24.0, 26.0, 28.0, 32.0]
    return dict(dt=0.01, energy_tol=1e-10, one_grain=(16.0, 60.0, 2.0),
                one_grain_sim=dict(phis=[20.0, 30.0, 45.0], t=1000.0),
                piles={10: dict(phis=grid, t_transient=200.0, t_average=200.0, replicas=4,
                                batches=4),
                       20: dict(phis=grid, t_transient=150.0, t_average=150.0, replicas=3,
                                batches=3),
                       50: dict(phis=[18.0, 22.0, 26.0, 30.0], t_transient=50.0,
                                t_average=50.0, replicas=2, batches=2)},
                profile_phis=[18.0, 22.0, 26.0, 32.0])


def figure_data(spec: dict, *, phi_s_deg: float = 40.0, J: float = 0.5, seed: int = 0,
                bar=None, say=None, checkpoint=None, resume: bool = False) -> tuple[dict, dict, dict]:
    """The ``full_compare`` figure's data: the exact N = 1 comparison (``one_grain_table``) and
    both models along the same descending staircase for each N of ``spec["piles"]``
    (``compare_piles``). ``granjax reproduce`` and ``compare`` both write it with
    ``granjax.figdata.write_figure``.

    Args:
        spec: a ``plan``-like dict (one_grain, piles, dt, energy_tol, profile_phis).
        phi_s_deg: static friction angle (deg).
        J: moment of inertia of a grain (m d^2, as ``granjax.Params.J``).
        seed: random starts (``PRNGKey(seed)`` folded with the replica).
        bar: a ``granjax.progress.Progress`` to advance, or None.
        say: a print-like callable for progress lines, or None.
        checkpoint, resume: see ``compare_piles``.

    Returns:
        tuple: (arrays for data.npz: ``n1_*`` (one grain, per angle), ``N{N}_*`` per pile,
        Ns, profile_phis, n1_scalars; table columns for data.csv (unequal lengths: pad with
        ``granjax.figdata.pad_columns``); numbers: dict(one_grain, piles)).
    """
    phi_s = math.radians(phi_s_deg)
    lo, hi, step = spec["one_grain"]
    g = one_grain_table(phi_s, J, np.arange(lo, hi + 1e-9, step))
    arrays = {f"n1_{k}": np.asarray(v, float) for k, v in g.items() if np.ndim(v) == 1}
    piles = {int(N): s for N, s in spec["piles"].items()}
    pa, pn = compare_piles(piles, phi_s_deg=phi_s_deg, J=J, dt=spec["dt"], seed=seed,
                           energy_tol=spec["energy_tol"], rho_paper=g["rho_paper"], bar=bar,
                           say=say, checkpoint=checkpoint, resume=resume)
    arrays.update(pa)
    arrays["Ns"] = np.array(sorted(piles))
    arrays["profile_phis"] = np.asarray(spec["profile_phis"], float)
    one = dict(restitution=g["restitution"], rho_paper=g["rho_paper"],
               phi_d_full_deg=g["phi_d_full_deg"], phi_d_rho1_deg=g["phi_d_rho1_deg"],
               phi_d_rho_paper_deg=g["phi_d_rho_paper_deg"], rho_fit_phi_d=g["rho_fit_phi_d"])
    arrays["n1_scalars"] = np.array([one[k] for k in sorted(one)])
    table = dict(one_grain_phi_deg=g["phi_deg"], one_grain_v_full=g["v_full"],
                 one_grain_v_rho1=g["v_rho1"], one_grain_rho_fit_velocity=g["rho_fit_velocity"])
    for N in sorted(piles):
        table[f"N{N}_phi_deg"] = pa[f"N{N}_phis"]
        for name in ("full", "rho1", "rho_paper"):
            for k in ("H_b", "H_b_err", "v_top", "v_top_err", "Gamma_s", "flowing"):
                table[f"N{N}_{name}_{k}"] = np.asarray(pa[f"N{N}_{name}_{k}"], float)
    return arrays, table, dict(one_grain=one, piles=pn)


def compare(quick: bool = True, out: str | Path = "compare_full_out", *, phi_s_deg: float = 40.0,
            J: float = 0.5, seed: int = 0, verbose: bool = True) -> dict:
    """Run the comparison and write ``out/full_compare/`` (PNG, data.npz, data.csv,
    meta.json: the figure ``full_compare`` of ``granjax reproduce``, same drawer) and
    ``out/compare_full.json`` (the numbers, plus the simulated N = 1 check). Enables float64.

    Args:
        quick: ``plan(quick)``.
        out: output folder (created).
        phi_s_deg: static friction angle (deg).
        J: moment of inertia of a grain (m d^2, as ``granjax.Params.J``).
        seed: random starts.
        verbose: print progress lines.

    Returns:
        dict: the content of compare_full.json (command, phi_s_deg, J, seed, wall_s (s),
        one_grain, piles).
    """
    drivers.enable_x64()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    spec = plan(quick)
    phi_s = math.radians(phi_s_deg)
    say = print if verbose else (lambda *a, **k: None)
    t_start = time.perf_counter()
    cmd = f"python -m granjax.full.compare {'--quick ' if quick else ''}--out {out}"

    # ---- N = 1, simulated (checks the integrator against the quadrature)
    sim = spec["one_grain_sim"]
    # omega0 = 2: start fast enough to land on the flowing orbit (rest is also stable)
    run1 = RunSpec(dt=spec["dt"], t_transient=sim["t"], t_average=sim["t"], batches=4, seed=seed,
                   omega0=2.0)
    res1, _, _ = full.sweep_full(Params.from_degrees(N=1, phi=20.0, phi_s=phi_s_deg, J=J),
                                 sim["phis"], run1, energy_tol=spec["energy_tol"])
    v_sim1 = np.array([r["v_mean"][0] for r in res1])
    v_ex1 = np.array([full.one_grain_full_mean_velocity(math.radians(p), phi_s, J)
                      for p in sim["phis"]])
    say("N = 1 simulated / exact - 1:", np.round(v_sim1 / v_ex1 - 1, 6))

    arrays, table, nums = figure_data(spec, phi_s_deg=phi_s_deg, J=J, seed=seed, say=say)
    nums["one_grain"]["simulated"] = dict(phi_deg=sim["phis"], v_sim=v_sim1.tolist(),
                                          v_exact=v_ex1.tolist(), t_transient=sim["t"],
                                          t_average=sim["t"])
    wall = time.perf_counter() - t_start
    meta = dict(figure="full_compare", title=TITLE, mode=spec_mode(quick),
                command=cmd, method="stickslip (Eq. (7)) / event-driven (full)",
                precision="float64", dt=spec["dt"], seed=seed, phi_s_deg=phi_s_deg, J=J,
                numbers=nums, settings=dict(_jsonable_plan(spec)), wall_s=wall,
                **provenance())
    png = figdata.write_figure(out, "full_compare", arrays, figdata.pad_columns(table), meta)
    summary = dict(command=cmd, phi_s_deg=phi_s_deg, J=J, seed=seed, wall_s=wall, **nums)
    (out / "compare_full.json").write_text(json.dumps(jsonable(summary), indent=1))
    say(f"wrote {png} and {out / 'compare_full.json'} ({wall:.0f} s)")
    return summary


def renumber(out: str | Path) -> dict:
    """Recompute the numbers (phi_d brackets, phi_half, fits) of ``out/full_compare`` from its
    data alone (no simulation) and rewrite its meta.json, PNG and ``out/compare_full.json``.

    Args:
        out: the folder of a ``compare`` (or ``granjax reproduce``) run.

    Returns:
        dict: the rewritten compare_full.json content (its ``piles`` renumbered).
    """
    out = Path(out)
    _, arrays, meta = figdata.load_figure(out / "full_compare")
    for N in np.asarray(arrays["Ns"]).tolist():
        d = meta["numbers"]["piles"][str(N)]
        for name in ("full", "rho1", "rho_paper"):
            if f"N{N}_{name}_H_b" not in arrays:
                continue
            r = {k: arrays[f"N{N}_{name}_{k}"] for k in ("H_b", "H_b_err", "flowing")}
            d[name].update(pile_numbers(arrays[f"N{N}_phis"], r, int(N)))
    figdata.write_data(out / "full_compare", arrays, meta)
    figdata.redraw(out / "full_compare")
    js = out / "compare_full.json"
    summary = json.loads(js.read_text()) if js.is_file() else {}
    summary["piles"] = meta["numbers"]["piles"]
    js.write_text(json.dumps(jsonable(summary), indent=1))
    return summary


def spec_mode(quick: bool) -> str:
    """The ``mode`` recorded in meta.json: ``"quick"`` or ``"full"``.

    Args:
        quick: quick plan.

    Returns:
        str: the mode.
    """
    return "quick" if quick else "full"


def _jsonable_plan(spec):
    return {k: ({str(n): v for n, v in s.items()} if k == "piles" else s) for k, s in spec.items()}


def _f(x):
    x = float(x)
    return x if math.isfinite(x) else None


# ------------------------------------------------------------------ N > 1: staircase protocol

def _flowing_replicas(hops_last):
    """Per replica: does the pile still move in the last batch (the top grain, i.e. the sum of
    the net hops of all layers, moved by >= 2 grains)? hops_last (R, N) -> (R,) bool. Counts a
    rigid block riding on a static pile (the full model's low-angle state) as flowing."""
    return np.abs(np.asarray(hops_last).sum(-1)) >= 2


def phi_d_bracket(phis_deg, flowing):
    """The phi_d bracket of a descending staircase: the lowest angle from which the flow
    survives at every larger angle of the grid, and the grid angle below it.

    Args:
        phis_deg: angles (deg), (A,), any order.
        flowing: (A,) bool, did the flow survive at each angle.

    Returns:
        tuple: (last angle at rest, first angle flowing), deg; either None where the grid does
        not bracket (everything flows, or nothing).
    """
    phis = np.asarray(phis_deg, float)
    f = np.asarray(flowing, bool)
    o = np.argsort(phis)
    phis, f = phis[o], f[o]
    if not f[-1]:
        return None, None
    i = phis.size - 1
    while i > 0 and f[i - 1]:
        i -= 1
    return (float(phis[i - 1]) if i > 0 else None), float(phis[i])


def half_depth_with_error(phis_deg, H, H_err, N):
    """``half_depth_angle`` of H and its spread from H -+ H_err.

    Args:
        phis_deg: angles (deg), (A,).
        H: flow depths (d), (A,).
        H_err: their standard errors (d), (A,) (NaN counts as 0).
        N: number of layers.

    Returns:
        tuple: (angle, deg, or None; spread, deg: half the distance between the crossings of
        H + err and H - err, None where one of them is not bracketed).
    """
    mid = half_depth_angle(phis_deg, H, N)
    e = np.nan_to_num(np.asarray(H_err, float), nan=0.0)
    hi = half_depth_angle(phis_deg, np.asarray(H) + e, N)
    lo = half_depth_angle(phis_deg, np.asarray(H) - e, N)
    err = 0.5 * abs(lo - hi) if (hi is not None and lo is not None) else None
    return mid, err


def staircase(model: str, params, phis_deg, run, *, energy_tol=None, bar=None, say=None) -> dict:
    """One model along a descending staircase in angle (``granjax reproduce``'s protocol):
    every replica starts randomly (key fold_in(PRNGKey(seed), r), the same start for both
    models) at the largest angle; each lower angle continues from the end state of the previous
    one, then runs ``run.t_transient`` and averages over ``run.t_average`` in ``run.batches``
    batches.

    Args:
        model: "full" (``granjax.full.steady_point_full``) or "eq7"
            (``granjax.ramp.steady_point``, Eq. (7) at ``params.rho``).
        params: a ``granjax.Params`` (its phi is replaced by each angle).
        phis_deg: angles (deg), (A,).
        run: a ``granjax.RunSpec`` (dt, durations in time units, replicas R, batches, seed).
        energy_tol: the full model's energy tolerance (None: its default).
        bar: a ``granjax.progress.Progress`` to advance, or None.
        say: a print-like callable for one line per angle, or None.

    Returns:
        dict: arrays in the order of ``phis_deg``: H_b, H_b_err, Gamma_s(_err), H_s, Gamma_b
        (A,), v, v_err (A, N) ((g d)^1/2), v_top(_err) (A,), flowing (A,) (at least half the
        replicas still moving in the last batch), flowing_replicas (A, R), and for the full
        model its per-point diagnostics (shocks, min_event_loss, max_drift, budget,
        sub_steps_per_step, rejected: (A, R)).

    Raises:
        ValueError: unknown ``model``.
    """
    phis = np.asarray(phis_deg, float)
    pts, carries = {}, None
    for phi in sorted(phis.tolist(), reverse=True):
        p = params.replace(phi=math.radians(phi))
        t0 = time.perf_counter()
        if model == "full":
            pt = full.steady_point_full(p, run, carries=carries, energy_tol=energy_tol, bar=bar)
        elif model == "eq7":
            run.check_stable(p)
            pt = ramp.steady_point(p, run, bar, carries)
        else:
            raise ValueError(f"model = {model!r}; choose 'full' or 'eq7'")
        carries = pt["carries"]
        pts[phi] = pt
        if say is not None:
            say(f"  {model} N = {params.N} {phi:g} deg: H_b = {pt['H_b']:.2f} +- "
                f"{pt['H_b_err']:.2g}, v_N = {pt['v_mean'][-1]:.3g} "
                f"({time.perf_counter() - t0:.1f} s)")
    order = [pts[float(x)] for x in phis]
    out = {k: np.array([pt[k] for pt in order], float)
           for k in ("H_b", "H_b_err", "Gamma_s", "Gamma_s_err", "H_s", "Gamma_b")}
    out["v"] = np.stack([pt["v_mean"] for pt in order])
    out["v_err"] = np.stack([pt["v_mean_err"] for pt in order])
    out["v_top"], out["v_top_err"] = out["v"][:, -1], out["v_err"][:, -1]
    fr = np.stack([_flowing_replicas(pt["hops_batches"][:, -1]) for pt in order])
    out["flowing_replicas"] = fr
    out["flowing"] = fr.mean(-1) >= 0.5
    if model == "full":
        for k in ("shocks", "min_event_loss", "max_drift", "budget", "sub_steps_per_step",
                  "rejected"):
            out[k] = np.stack([np.asarray(pt[k], float) for pt in order])
    return out


def pile_numbers(phis_deg, r: dict, N: int) -> dict:
    """phi_d bracket, phi_c (H_b = N/2, with its spread) and the guideline fit
    H_b = alpha sin(phi)/sin(phi_c - phi) (``granjax.fits.fit_set``: over the flowing,
    unsaturated points, errors floored at 5 %) of one staircase.

    Args:
        phis_deg: angles (deg), (A,), any order.
        r: ``{"H_b", "H_b_err", "flowing"}`` arrays (A,) in the order of ``phis_deg``.
        N: number of layers.

    Returns:
        dict: phi_d_rest_deg, phi_d_flow_deg, phi_d_deg (their mean), phi_half_deg,
        phi_half_err_deg (deg or None), fit (``granjax.fits.fit_divergence`` dict or None),
        fit_used (list of A bools, in the order of ``phis_deg``).
    """
    phis = np.asarray(phis_deg, float)
    o = np.argsort(phis)  # the helpers below read the grid in increasing angle
    H, H_err, flowing = (np.asarray(r[k])[o] for k in ("H_b", "H_b_err", "flowing"))
    rest, flow = phi_d_bracket(phis[o], flowing)
    half, half_err = half_depth_with_error(phis[o], H, H_err, N)
    use_sorted, fit = fit_set(phis[o], H, H_err, flowing, N)
    use = np.zeros(phis.size, bool)
    use[o] = use_sorted
    if fit is not None and fit.get("at_bound"):
        fit = dict(fit, note="phi_c at the search bound: no divergence resolved")
    return dict(phi_d_rest_deg=rest, phi_d_flow_deg=flow,
                phi_d_deg=None if rest is None or flow is None else 0.5 * (rest + flow),
                phi_half_deg=half, phi_half_err_deg=half_err, fit=fit,
                fit_used=np.asarray(use, bool).tolist())


def compare_piles(Ns_spec: dict, *, phi_s_deg=40.0, J=0.5, dt=0.01, seed=0, energy_tol=1e-10,
                  rho_paper=None, bar=None, say=None, checkpoint=None,
                  resume: bool = False) -> tuple[dict, dict]:
    """Both models along the same descending staircase for each N of ``Ns_spec``: the full
    model, Eq. (7) at rho = 1 and (if ``rho_paper``) at rho = rho_paper.

    Args:
        Ns_spec: ``{N: dict(phis, t_transient, t_average, replicas, batches)}`` (deg, time
            units).
        phi_s_deg: static friction angle (deg).
        J: moment of inertia of a grain (m d^2, as ``granjax.Params.J``).
        dt: time step (time units).
        seed: random starts (the same for both models).
        energy_tol: the full model's energy tolerance.
        rho_paper: a third model, Eq. (7) at this rho, or None.
        bar: a ``granjax.progress.Progress`` to advance, or None.
        say: a print-like callable for progress lines, or None.
        checkpoint: a folder, or None; each finished staircase (one N, one model) is written
            there atomically (``granjax.checkpoint``, ``full_compare_N{N}_{model}.npz``, with
            its settings).
        resume: a staircase whose checkpoint exists is loaded instead of run (a file of other
            settings is refused: ``CheckpointError``, nothing overwritten).

    Returns:
        tuple: (arrays: ``N{N}_phis`` and
        ``N{N}_{full,rho1,rho_paper}_{H_b,H_b_err,v,v_err,Gamma_s,...}``; numbers
        ``{str(N): {"settings": ..., model: pile_numbers + wall_s (s), rho, pile_time_units and
        for the full model its conservation diagnostics (largest drift, budget, smallest event
        loss, sub-steps)}}``).
    """
    arrays, nums = {}, {}
    for N, s in Ns_spec.items():
        N = int(N)
        run = RunSpec(dt=dt, t_transient=s["t_transient"], t_average=s["t_average"],
                      replicas=s["replicas"], batches=s["batches"], seed=seed)
        p = Params.from_degrees(N=N, phi=float(max(s["phis"])), phi_s=phi_s_deg, J=J)
        models = [("full", "full", p), ("rho1", "eq7", p.replace(rho=1.0))]
        if rho_paper is not None:
            models.append(("rho_paper", "eq7", p.replace(rho=float(rho_paper))))
        phis = np.asarray(s["phis"], float)
        arrays[f"N{N}_phis"] = phis
        nums[str(N)] = dict(settings=dict(s, phis=phis.tolist(), dt=dt, seed=seed,
                                          energy_tol=energy_tol, protocol="descending"))
        for name, kind, pp in models:
            t0 = time.perf_counter()
            path = None if checkpoint is None else Path(checkpoint) / f"full_compare_N{N}_{name}.npz"
            settings = dict(N=N, model=kind, rho=float(pp.rho), phi_s_deg=phi_s_deg, J=J,
                            energy_tol=energy_tol if kind == "full" else None,
                            phis=phis.tolist(), dt=dt, seed=seed, **{k: s[k] for k in (
                                "t_transient", "t_average", "replicas", "batches")})
            if path is not None and resume and path.exists():
                f = ck.load(path, settings, required=("wall_s",))
                wall = float(f.pop("wall_s"))
                r = {k: v for k, v in f.items() if k not in ("settings", "provenance")}
                if bar is not None:  # the staircase's share of the bar (3 models per N)
                    bar.update(len(phis) * s["replicas"] * round((s["t_transient"] + s["t_average"]) / dt))
                if say is not None:
                    say(f"N = {N} {name}: loaded from {path}")
            else:
                r = staircase(kind, pp, phis, run, energy_tol=energy_tol, bar=bar, say=say)
                wall = time.perf_counter() - t0
                if path is not None:
                    ck.save(path, {k: np.asarray(v) for k, v in r.items()}, settings, wall_s=wall)
            for k, v in r.items():
                arrays[f"N{N}_{name}_{k}"] = np.asarray(v)
            n = pile_numbers(phis, r, N)
            n.update(wall_s=wall, rho=None if kind == "full" else float(pp.rho),
                     pile_time_units=len(phis) * s["replicas"] * (s["t_transient"] + s["t_average"]))
            if kind == "full":
                n.update(max_energy_drift_between_shocks=float(np.max(r["max_drift"])),
                         max_abs_budget=float(np.max(np.abs(r["budget"]))),
                         min_event_loss=float(np.min(r["min_event_loss"])),
                         sub_steps_per_step=[float(np.min(r["sub_steps_per_step"])),
                                             float(np.max(r["sub_steps_per_step"]))])
            nums[str(N)][name] = n
            if say is not None:
                say(f"N = {N} {name}: {wall:.0f} s; phi_d in ({n['phi_d_rest_deg']}, "
                    f"{n['phi_d_flow_deg']}], phi_half {n['phi_half_deg']}")
    return arrays, nums


def main(argv=None) -> int:
    """``python -m granjax.full.compare [--quick] [--out DIR] [--seed S] [--renumber]``.

    Args:
        argv: command-line arguments (default ``sys.argv[1:]``).

    Returns:
        int: the exit status (0).
    """
    ap = argparse.ArgumentParser(prog="python -m granjax.full.compare", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="N = 10 only, short runs (about 25 s)")
    ap.add_argument("--out", default="compare_full_out", help="output folder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--renumber", action="store_true",
                    help="recompute the numbers of --out from its data (no simulation)")
    a = ap.parse_args(argv)
    if a.renumber:
        renumber(a.out)
        return 0
    compare(quick=a.quick, out=a.out, seed=a.seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
