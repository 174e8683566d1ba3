"""The data of each figure from the stages: one builder per figure in ``BUILDERS``.

A builder takes a ``Reproduction`` (whose ``stage`` runs the simulations it needs, once) and
returns ``(arrays, table, info)``: every array the picture is drawn from (data.npz), the
plotted points as columns (data.csv), and ``dict(numbers=..., settings=...)`` for meta.json
(the figure's key numbers, compared with the paper's in comparison.md, and the settings of the
stages it came from). The pictures themselves are drawn by ``granjax.plots`` from that data.

Angles in degrees, times in (d/g)^1/2, velocities in (g d)^1/2, depths in grain diameters.
Error bars: standard errors from replicas or batch means; along a ramp (one average per
window) from the scatter of neighbouring windows (``granjax.fits.window_err``, computed here
from the windows' values: no simulated number changes).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from .. import exact
from ..figdata import pad_columns
from ..fits import ALPHA_PAPER, fit_set, fit_set_fixed_alpha, window_err
from ..ramp import FLOW_LAYERS, plateau_depth, plateau_of
from .classify import (
    STATE_KEYS,
    STATES,
    branch_at,
    classify_top,
    flowing,
    half_depth_angle,
    moving_block,
    n_moving,
    ramp_reading,
    ramps_summary,
    reach_bottom,
    reversibility,
    spread,
    sweep_phi_d,
)
from .config import FIG_SETS, SETS
from .stages import Reproduction

__all__ = ["BUILDERS", "builder", "build", "build_fig3", "build_fig4", "build_fig5",
           "build_fig6", "build_fig7", "build_parameter_sets",
           "build_fig11", "build_hysteresis", "build_metastable", "build_full_compare",
           "scheme_numbers", "ramp_numbers", "set_numbers", "metastable_numbers",
           "PLATEAU_M", "PAPER_H_16", "PAPER_PHI_D"]

PLATEAU_M = tuple(range(1, 9))
"""The m of the quantised depths H_b = 2 m (m + 1) / (2 m + 1) marked in the figures."""

PAPER_H_16 = 3.0
"""The paper's flow depth at 16 deg (Sec. III B)."""

PAPER_PHI_D = 16.0
"""The paper's phi_d (Sec. III C), deg."""

BUILDERS: dict = {}
"""``{figure name: builder(rep) -> (arrays, table, info)}``, filled by ``@builder``."""


def builder(name: str):
    """Register the decorated function as the builder of figure ``name`` in ``BUILDERS``.

    Args:
        name: a figure of ``granjax.reproduce.FIGURES``.

    Returns:
        the decorator (it returns the function unchanged).
    """
    def deco(f):
        BUILDERS[name] = f
        return f
    return deco


def build(rep: Reproduction, fig: str) -> tuple[dict, dict, dict]:
    """The data of one figure from the stages (run on first use).

    Args:
        rep: the ``Reproduction`` whose stages to use.
        fig: a figure name (a key of ``BUILDERS``).

    Returns:
        tuple: (arrays for data.npz, table columns for data.csv (equal lengths),
        ``dict(numbers=..., settings=...)`` for meta.json).

    Raises:
        KeyError: an unknown figure.
    """
    return BUILDERS[fig](rep)


# ------------------------------------------------------------------------ shared pieces

def _cfg_echo(s):
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in s.items()}


def _one_grain(phis_deg, phi_s=40.0, rho=1.0, J=0.5):
    """Mean velocity of one grain on the rough bottom (exact, Eq. (7)) at angles in deg."""
    return np.asarray(exact.one_grain_mean_velocity(np.radians(phis_deg), math.radians(phi_s), rho, J))


def _sweep_table(prefix, r):
    return {f"{prefix}phi_deg": r["phis"], f"{prefix}H_b": r["H_b"], f"{prefix}H_b_err": r["H_b_err"],
            f"{prefix}H_s": r["H_s"], f"{prefix}Gamma_b": r["Gamma_b"], f"{prefix}Gamma_s": r["Gamma_s"]}


def _sorted_windows(d):
    """A ramp's windows by increasing angle: (phi, H_b, H_b_err (window_err in ramp order),
    v, hopping layers)."""
    phi = np.asarray(d["phi_deg"], float)
    err = window_err(d["H_b"])
    o = np.argsort(phi, kind="stable")
    return phi[o], np.asarray(d["H_b"], float)[o], err[o], np.asarray(d["v"], float)[o], \
        n_moving(d["hops"])[o]


def scheme_numbers(d: dict, N: int) -> dict:
    """The numbers of one descending ramp that the paper's scheme is judged on: where the flow
    reaches the bottom, phi_d and phi_stop (``ramp_reading``), H_b at 20 deg (interpolated
    between windows), and the guideline fit of its windows' H_b(phi) with alpha free and at
    2.5 (``granjax.fits.fit_set`` on the windows where >= 3 layers hop, the others' H_b left
    out; error bars: ``window_err``).

    Args:
        d: a ramp (``phi_deg``, ``hops``, ``v``, ``H_b``), or ``dict(error=...)`` for a run that
            failed (blew up).
        N: layers of the pile.

    Returns:
        dict: reach_bottom_deg, phi_d_deg, phi_d_below_deg, phi_stop_deg, H_b_at_20,
        fit (or None), fit_alpha_2_5 (or None); ``error`` for a failed run.
    """
    if "error" in d:
        return dict(error=str(d["error"]))
    rd = ramp_reading(d)
    p, H, e, v, nh = _sorted_windows(d)
    flow = nh >= FLOW_LAYERS
    Hf = np.where(flow, H, np.nan)  # a pile at rest has no depth (the naive scheme's creeping
    # rest gives large spurious H_b, which would set the saturation cut of fit_points)
    _, fit = fit_set(p, Hf, e, flow, N)
    _, fit25 = fit_set_fixed_alpha(p, Hf, e, flow, N)
    H20 = float(np.interp(20.0, p, H)) if p.min() <= 20.0 <= p.max() else None
    return dict(reach_bottom_deg=reach_bottom(p, v), phi_d_deg=rd["phi_d"],
                phi_d_below_deg=rd["phi_d_below"], phi_stop_deg=rd["phi_stop"],
                phi_stop_below_deg=rd["phi_stop_below"], H_b_at_20=H20, fit=fit,
                fit_alpha_2_5=fit25)


def _spread_of(rows, *path):
    vals = []
    for r in rows:
        x = r
        for k in path:
            x = None if x is None else x.get(k)
        vals.append(x)
    return spread(vals)


def ramp_numbers(downs, up: dict | None, N: int, *, lo: float = 16.0, naive: dict | None = None
                 ) -> dict:
    """The numbers of Figs. 5-6 and the hysteresis figure from the ramps (pure: the ramps are
    dicts of window arrays).

    Args:
        downs: the descending ramps (one per seed; the first is the one drawn).
        up: the increasing ramp (random start at ``lo``), or None.
        N: layers of the pile.
        lo: the angle of the paper's "H = 3 at 16 deg" and the lower end of the reversibility
            test (deg).
        naive: ``{dt: ramp or dict(error=...)}`` of the naive scheme on the same descending
            ramp, or None.

    Returns:
        dict: phi_d_down_deg (mean over the seeds where measured, None when none is),
        phi_d_down (``spread``), phi_stop_down (``spread``), phi_d_not_reached (seeds whose last
        window still flows), phi_d_below_deg (their bound), states_down (``ramps_summary``:
        per_ramp segments and states_met), H_at_16 (``branch_at`` of ``up`` and of every
        descending ramp), H_b_at_16_up, H_s_at_16_up, H_b_at_16_down, H_s_at_16_down (means),
        reversibility (``reversibility`` of the first descending ramp and ``up``, from ``lo``),
        reversibility_seeds (mean relative difference per seed), scheme (``accurate``: the
        ``spread`` over the seeds of each ``scheme_numbers`` entry and the per-seed values;
        ``naive``: ``{dt: scheme_numbers}``).
    """
    downs = list(downs)
    summ = ramps_summary(downs)
    nums: dict = {}
    nums["phi_d_down"] = summ["phi_d"]
    nums["phi_d_down_deg"] = summ["phi_d"]["mean"]
    nums["phi_stop_down"] = summ["phi_stop"]
    nums["phi_d_not_reached"] = summ["phi_d_not_reached"]
    below = [r["phi_d_below"] for r in summ["per_ramp"] if r["phi_d_below"] is not None]
    nums["phi_d_below_deg"] = min(below) if below else None
    nums["states_down"] = dict(states_met=summ["states_met"], n_ramps=summ["n_ramps"],
                               per_ramp=[dict(segments=r["states"]["segments"],
                                              not_met=r["states"]["not_met"],
                                              phi_first=r["phi_first"], phi_last=r["phi_last"])
                                         for r in summ["per_ramp"]])
    nums["ramp_range_deg"] = [summ["per_ramp"][0]["phi_first"], summ["per_ramp"][0]["phi_last"]] \
        if downs else None
    nums["window_deg"] = float(np.median(np.abs(np.diff(downs[0]["phi_deg"])))) \
        if downs and len(downs[0]["phi_deg"]) > 1 else None
    h16 = dict(down=[branch_at(d, lo, half_width=1.0) for d in downs])
    if up is not None:
        h16["up"] = branch_at(up, lo, half_width=1.0)
        nums["H_b_at_16_up"] = h16["up"]["H_b"]
        nums["H_s_at_16_up"] = h16["up"]["H_s"]
    nums["H_at_16"] = h16
    nums["H_b_at_16_down"] = spread([b["H_b"] for b in h16["down"]])["mean"]
    nums["H_s_at_16_down"] = spread([b["H_s"] for b in h16["down"]])["mean"]
    if up is not None and downs:
        nums["reversibility"] = reversibility(downs[0], up, lo=lo)
        nums["reversibility_seeds"] = [(reversibility(d, up, lo=lo) or {}).get("mean_rel_diff")
                                       for d in downs]
    acc = [scheme_numbers(d, N) for d in downs]
    scheme = dict(accurate=dict(
        per_seed=acc,
        **{k: _spread_of(acc, k) for k in ("reach_bottom_deg", "phi_d_deg", "phi_stop_deg",
                                          "H_b_at_20")},
        alpha=_spread_of(acc, "fit", "alpha"), phi_c=_spread_of(acc, "fit", "phi_c"),
        phi_c_alpha_2_5=_spread_of(acc, "fit_alpha_2_5", "phi_c")))
    if naive:
        scheme["naive"] = {f"{float(dt):g}": scheme_numbers(r, N) for dt, r in naive.items()}
    nums["scheme"] = scheme
    return nums


def set_numbers(phis, H_b, H_b_err, flow, N: int, v1=None, vN=None, params=None):
    """The numbers of one parameter set of Figs. 8-10 (pure): the guideline fit with alpha
    free and at 2.5, the model-free phi_c (H_b = N/2, and where the flow reaches the bottom:
    v_1 > 1 % of v_N), phi_d (``sweep_phi_d``: flagged when it is the grid's lowest angle) and
    the finite-depth ranges phi_c - phi_d of each phi_c.

    Args:
        phis: (A,) angles (deg), increasing.
        H_b, H_b_err: (A,) depths and their standard errors (d).
        flow: (A,) bool, the flow survived (``flowing``).
        N: layers of the pile.
        v1, vN: (A,) bottom and surface velocities, or None (no bottom-reaching angle).
        params: the set's parameters (echoed).

    Returns:
        tuple: (points fitted (A,) bool, the free fit dict or None, numbers dict: params, fit,
        fit_alpha_2_5, alpha_phi_c_corr, phi_c_half_deg, phi_c_half_err_deg, phi_c_bottom_deg,
        phi_d_deg, phi_d_at_grid_edge, lowest_grid_deg, finite_depth_range_deg (fit),
        finite_depth_range_alpha_2_5_deg, finite_depth_range_half_deg,
        finite_depth_range_bottom_deg; a range is a lower bound when phi_d is at the grid's
        edge).
    """
    phis = np.asarray(phis, float)
    H_b = np.asarray(H_b, float)
    use, fit = fit_set(phis, H_b, H_b_err, flow, N)
    _, fit25 = fit_set_fixed_alpha(phis, H_b, H_b_err, flow, N, ALPHA_PAPER)
    half = half_depth_angle(phis, H_b, N, H_b_err)
    bottom = None
    if v1 is not None and vN is not None:
        bottom = reach_bottom(phis, np.stack([np.asarray(v1, float), np.asarray(vN, float)], -1))
    pd = sweep_phi_d(phis, flow)

    def rng(pc):
        return None if pc is None or pd["value"] is None else float(pc - pd["value"])
    good = fit if fit and not fit.get("at_bound") else None
    good25 = fit25 if fit25 and not fit25.get("at_bound") else None
    nums = dict(params=params or {}, fit=fit, fit_alpha_2_5=fit25,
                alpha_phi_c_corr=fit.get("corr") if fit else None,
                phi_c_half_deg=half["value"], phi_c_half_err_deg=half["err"],
                phi_c_bottom_deg=bottom, phi_d_deg=pd["value"],
                phi_d_at_grid_edge=pd["at_grid_edge"], lowest_grid_deg=pd["lowest_grid_deg"],
                finite_depth_range_deg=rng(good["phi_c"]) if good else None,
                finite_depth_range_alpha_2_5_deg=rng(good25["phi_c"]) if good25 else None,
                finite_depth_range_half_deg=rng(half["value"]),
                finite_depth_range_bottom_deg=rng(bottom))
    return use, fit, nums


def metastable_numbers(phis, hops_last, ramp_d: dict) -> dict:
    """Footnote [9]'s numbers (pure): the states of random starts per angle and along the
    decreasing ramp.

    Args:
        phis: (A,) angles of the random starts (deg), increasing.
        hops_last: (A, R, N) net hops of the last batch of every replica.
        ramp_d: the decreasing ramp (``phi_deg``, ``hops``, ``H_b``).

    Returns:
        dict: counts (A, 5) per state, all_rest_up_to_deg, states_seen ({angle: [states]}),
        random_states_met ({state key: [lo, hi] angles}), ramp_final_state,
        ramp_final_phi_deg, ramp (``ramp_reading``: phi_d, phi_stop, states along the ramp),
        ramp_plateaus ({m: [lo, hi]}: angles of the ramp's windows on the quantised depth of m
        layers).
    """
    phis = np.asarray(phis, float)
    st = classify_top(hops_last)  # (A, R)
    counts = np.stack([(st == i).sum(-1) for i in range(len(STATES))], -1)
    rest_all = counts[:, 0] == counts.sum(-1)
    k = 0
    while k < len(rest_all) and rest_all[k]:
        k += 1
    seen = {f"{p:g}": [STATES[i] for i in range(len(STATES)) if counts[a, i]]
            for a, p in enumerate(phis)}
    met = {}
    for i, key in enumerate(STATE_KEYS):
        at = phis[counts[:, i] > 0]
        if at.size:
            met[key] = [float(at.min()), float(at.max())]
    rs = classify_top(ramp_d["hops"])
    m = plateau_of(ramp_d["H_b"], ramp_d.get("H_s"))
    pr = np.asarray(ramp_d["phi_deg"], float)
    plats = {str(int(q)): [float(pr[m == q].min()), float(pr[m == q].max())]
             for q in sorted(set(m.tolist())) if q > 0}
    return dict(counts=counts, all_rest_up_to_deg=float(phis[k - 1]) if k else float("nan"),
                states_seen=seen, random_states_met=met,
                random_states_not_met=[s for s in STATE_KEYS if s not in met],
                ramp_final_state=STATES[int(rs[-1])], ramp_final_phi_deg=float(pr[-1]),
                ramp=ramp_reading(ramp_d), ramp_plateaus=plats)


def _window_errors(arrays, table, tag, x, keys=("H_b", "H_s", "Gamma_b", "Gamma_s")):
    """The error bars of a ramp's windows (``granjax.fits.window_err``: the scatter of
    neighbouring windows about their local trend; a window holds one average, no batches) of
    ``keys`` and the surface velocity, as ``{tag}_{key}_err`` in the arrays and the table."""
    for k in keys:
        if k in x:
            arrays[f"{tag}_{k}_err"] = table[f"{tag}_{k}_err"] = window_err(x[k])
    arrays[f"{tag}_vN_err"] = table[f"{tag}_vN_err"] = window_err(x["v"][:, -1])


def _ramps_common(rep):
    """The part of Figs. 5, 6 and the hysteresis figure common to all three: both ramps'
    windows (arrays, table), every seed's descending ramp and the naive scheme's (arrays),
    the quantised depths, the ramp settings and ``ramp_numbers``. Returns (down, up, arrays,
    table, settings, numbers)."""
    cfg = rep.cfg
    R = rep.stage("ramps")
    d, u = R["down"], R["up"]
    downs = R.get("downs") or [d]
    naive = R.get("naive") or {}
    arrays, table = {}, {}
    for tag, x in (("down", d), ("up", u)):
        for k in ("phi_deg", "H_b", "H_s", "Gamma_b", "Gamma_s", "t"):
            arrays[f"{tag}_{k}"] = x[k]
            table[f"{tag}_{k}"] = x[k]
        arrays[f"{tag}_vN"] = x["v"][:, -1]
        arrays[f"{tag}_n_moving"] = n_moving(x["hops"])
        arrays[f"{tag}_state"] = classify_top(x["hops"])
        arrays[f"{tag}_plateau"] = plateau_of(x["H_b"], x["H_s"])
        _window_errors(arrays, table, tag, x)
    def padded(rows, key):
        W = max([len(x[key]) for x in rows if key in x] or [1])
        out = np.full((len(rows), W), np.nan)
        for i, x in enumerate(rows):
            if key in x:
                out[i, :len(x[key])] = np.asarray(x[key], float)
        return out
    arrays["seeds_phi_deg"] = padded(downs, "phi_deg")
    arrays["seeds_H_b"] = padded(downs, "H_b")
    arrays["seeds_n_moving"] = padded([dict(n=n_moving(x["hops"])) for x in downs], "n")
    if naive:
        dts = sorted(naive, reverse=True)
        arrays["naive_dts"] = np.array(dts, float)
        arrays["naive_phi_deg"] = padded([naive[k] for k in dts], "phi_deg")
        # only windows in which a layer hops: the naive scheme's rest creeps, and the H_b of
        # a creeping rest is noise (up to ~N)
        arrays["naive_H_b"] = padded([dict(H_b=np.where(n_moving(naive[k]["hops"]) >= 1,
                                                        naive[k]["H_b"], np.nan))
                                      if "hops" in naive[k] else {} for k in dts], "H_b")
    arrays["plateau_m"] = np.array(PLATEAU_M)
    arrays["plateau_H_b"] = plateau_depth(np.array(PLATEAU_M))
    table = pad_columns(table)
    s = cfg["ramps"]
    settings = dict(stage=_cfg_echo(s), run=d["run"], rate_units="rad per time unit",
                    rate_deg=math.degrees(s["rate"]),
                    seeds=[x.get("replica", i) for i, x in enumerate(downs)],
                    naive_runs={f"{float(k):g}": (v.get("run") if "run" in v else
                                                  dict(error=v.get("error")))
                                for k, v in naive.items()})
    nums = ramp_numbers(downs, u, R["N"], lo=float(s.get("lo_up", s.get("lo", 16.0))),
                        naive=naive)
    return d, u, arrays, table, settings, nums


def _sets_figure(rep, fig):
    """Figs. 8-10: H_b of each parameter set of ``FIG_SETS[fig]`` with the guideline fits and
    the model-free phi_c (``set_numbers``)."""
    cfg = rep.cfg
    arrays, table, nums = {}, {}, {}
    N = cfg["sets"]["N"]
    names = FIG_SETS[fig]
    for name in names:
        r = rep.stage(("set", name))
        flow = flowing(r)
        v1, vN = r["v"][:, 0], r["v"][:, -1]
        use, fit, num = set_numbers(r["phis"], r["H_b"], r["H_b_err"], flow, N, v1, vN,
                                    params=SETS[name][0])
        arrays[f"{name}_phis"] = r["phis"]
        arrays[f"{name}_H_b"] = r["H_b"]
        arrays[f"{name}_H_b_err"] = r["H_b_err"]
        arrays[f"{name}_fit_used"] = use
        arrays[f"{name}_flowing"] = flow
        arrays[f"{name}_v1"] = v1
        arrays[f"{name}_vN"] = vN
        if fit:
            arrays[f"{name}_fit"] = np.array([fit["alpha"], fit["alpha_err"], fit["phi_c"], fit["phi_c_err"]])
        if num["fit_alpha_2_5"]:
            f25 = num["fit_alpha_2_5"]
            arrays[f"{name}_fit_alpha_2_5"] = np.array([f25["alpha"], f25["phi_c"], f25["phi_c_err"]])
        if num["phi_c_half_deg"] is not None:
            arrays[f"{name}_phi_c_half"] = np.array(num["phi_c_half_deg"])
        table.update({f"{name}_{k}": v for k, v in _sweep_table("", r).items()})
        table[f"{name}_fit_used"] = use.astype(int)
        nums[name] = num
    arrays["sets"] = np.array(names)
    return arrays, pad_columns(table), dict(numbers=nums, settings=dict(
        stage=_cfg_echo(cfg["sets"]), ranges={n: SETS[n][1] for n in names},
        run=rep.stage(("set", names[0]))["run"]))


# ------------------------------------------------------------------------ the figures

@builder("fig3")
def build_fig3(rep: Reproduction) -> tuple[dict, dict, dict]:
    """Fig. 3: the pile at 24 deg (final state of one chain, the surface moving block in every
    snapshot) and its mean velocity profile.

    Args:
        rep: the ``Reproduction`` (stage ``snapshot``).

    Returns:
        tuple: (arrays, table, info) as ``build``.
    """
    cfg = rep.cfg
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


@builder("fig4")
def build_fig4(rep: Reproduction) -> tuple[dict, dict, dict]:
    """Fig. 4: mean velocity profiles from 16 to 35 deg; the angle from which the flow reaches
    the bottom (v_1 > 1 % of v_N).

    Args:
        rep: the ``Reproduction`` (stage ``profiles``).

    Returns:
        tuple: (arrays, table, info) as ``build``.
    """
    cfg = rep.cfg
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


@builder("fig5")
def build_fig5(rep: Reproduction) -> tuple[dict, dict, dict]:
    """Fig. 5: velocity gradients Gamma_s, Gamma_b along the decreasing and increasing ramps,
    and the exact velocity of one grain on the rough bottom.

    Args:
        rep: the ``Reproduction`` (stage ``ramps``).

    Returns:
        tuple: (arrays, table, info) as ``build``.
    """
    cfg = rep.cfg
    d, u, arrays, table, settings, rn = _ramps_common(rep)
    nums = {k: rn[k] for k in _PHI_D_KEYS if k in rn}
    g = np.linspace(7.0, 40.0, 200)
    arrays["one_grain_phi_deg"] = g
    arrays["one_grain_v"] = _one_grain(g)
    lo = float(cfg["ramps"].get("lo_up", cfg["ramps"].get("lo", 16.0)))
    for tag, x in (("down", d), ("up", u)):
        keep = np.asarray(x["phi_deg"]) >= lo - 0.5  # the flowing range the paper draws
        v1 = _one_grain(x["phi_deg"][keep])
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = x["Gamma_s"][keep] / v1
        ratio = ratio[np.isfinite(ratio)]
        nums[f"Gamma_s_over_one_grain_{tag}"] = dict(
            median=float(np.median(ratio)), min=float(np.min(ratio)), max=float(np.max(ratio)),
            above_deg=lo - 0.5) if ratio.size else None
    i = int(np.argmin(np.abs(u["phi_deg"] - lo)))
    nums["Gamma_b_over_Gamma_s_at_16_up"] = float(u["Gamma_b"][i] / u["Gamma_s"][i]) if u["Gamma_s"][i] else None
    return arrays, table, dict(numbers=nums, settings=settings)


_PHI_D_KEYS = ("phi_d_down_deg", "phi_d_down", "phi_stop_down", "phi_d_not_reached",
               "phi_d_below_deg", "ramp_range_deg", "window_deg")


@builder("fig6")
def build_fig6(rep: Reproduction) -> tuple[dict, dict, dict]:
    """Fig. 6: flow depths H_b, H_s along the ramps, the uncoupled trap-depth estimate
    Gamma_s^2 / [1 - cos(phi_s - phi)], and the reversibility of H_b between the ramps.

    Args:
        rep: the ``Reproduction`` (stage ``ramps``).

    Returns:
        tuple: (arrays, table, info) as ``build``.
    """
    d, u, arrays, table, settings, nums = _ramps_common(rep)
    phis = np.radians(d["phi_deg"])
    est = d["Gamma_s"] ** 2 / (1 - np.cos(math.radians(40.0) - phis))
    arrays["trap_estimate_phi_deg"] = d["phi_deg"]
    arrays["trap_estimate_H"] = est
    nums.update(H_b_top_down=float(d["H_b"][0]), phi_top_down=float(d["phi_deg"][0]),
                plateau_H_b={str(m): float(h) for m, h in zip(PLATEAU_M, arrays["plateau_H_b"])})
    return arrays, table, dict(numbers=nums, settings=settings)


@builder("hysteresis")
def build_hysteresis(rep: Reproduction) -> tuple[dict, dict, dict]:
    """Sec. III C: the decreasing and increasing ramps from random starts and the increasing
    ramp from rest, with the angle at which motion from rest starts.

    Args:
        rep: the ``Reproduction`` (stages ``ramps`` and ``rest``).

    Returns:
        tuple: (arrays, table, info) as ``build``.
    """
    cfg = rep.cfg
    d, u, arrays, table, settings, rn = _ramps_common(rep)
    nums = {k: rn[k] for k in _PHI_D_KEYS if k in rn}
    rr = rep.stage("rest")
    moved = (rr["held_frac"] < 1).any(-1) | (rr["hops"] != 0).any(-1)  # any release
    onset = float(rr["phi_deg"][np.argmax(moved)]) if moved.any() else float("nan")
    half = 0.5 * rr["window"] * abs(rr["rate"]) * 180 / math.pi
    for k in ("phi_deg", "H_b", "Gamma_s", "t"):
        arrays[f"rest_{k}"] = rr[k]
    arrays["rest_vN"] = rr["v"][:, -1]
    _window_errors(arrays, {}, "rest", rr, keys=("H_b", "Gamma_s"))
    arrays["rest_n_moving"] = n_moving(rr["hops"])
    arrays["onset_deg"] = onset
    nums.update(onset_from_rest_deg=onset, onset_window_half_width_deg=half)
    settings["rest"] = cfg["rest"]
    settings["rest_run"] = rr["run"]
    return arrays, table, dict(numbers=nums, settings=settings)


@builder("fig7")
def build_fig7(rep: Reproduction) -> tuple[dict, dict, dict]:
    """Fig. 7: flow depth H_b against the angle for N = 10 to 50.

    Args:
        rep: the ``Reproduction`` (stages ``profiles`` (the largest N) and ``depth_N``).

    Returns:
        tuple: (arrays, table, info) as ``build``.
    """
    cfg = rep.cfg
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
    return arrays, pad_columns(table), dict(numbers=nums, settings=dict(
        depth_N=_cfg_echo(cfg["depth_N"]), profiles=_cfg_echo(cfg["profiles"]),
        run=prof["run"]))


def build_parameter_sets(rep: Reproduction, fig: str) -> tuple[dict, dict, dict]:
    """Figs. 8-10: flow depth H_b of the parameter sets of ``FIG_SETS[fig]`` (Fig. 8: rho = 1
    and 2; Fig. 9: phi_s = 35 to 50 deg; Fig. 10: J = 0.25 to 1), each with the guideline fit
    alpha sin(phi) / sin(phi_c - phi) (``granjax.fits.fit_set``).

    Args:
        rep: the ``Reproduction`` (stages ``("set", name)`` of ``FIG_SETS[fig]``).
        fig: ``"fig8"``, ``"fig9"`` or ``"fig10"``.

    Returns:
        tuple: (arrays, table, info) as ``build``.
    """
    return _sets_figure(rep, fig)


for _fig in ("fig8", "fig9", "fig10"):  # one builder, three figures
    builder(_fig)(functools.partial(build_parameter_sets, fig=_fig))


@builder("fig11")
def build_fig11(rep: Reproduction) -> tuple[dict, dict, dict]:
    """Fig. 11: the trapping model's profile at 24 deg against the no-trap averaged model
    (linear) and the viscous and Bagnold shapes scaled to the same v_N and H_b.

    Args:
        rep: the ``Reproduction`` (stage ``snapshot``).

    Returns:
        tuple: (arrays, table, info) as ``build``.
    """
    pt = rep.stage("snapshot")
    s = rep.cfg["snapshot"]
    N = s["N"]
    v = pt["v_mean"]
    avg = np.asarray(exact.averaged_profile(N, math.radians(s["phi"]), math.radians(40.0), 1.0))
    z = np.arange(N)[::-1].astype(float)  # depth below the free surface, layer N at z = 0
    H = pt["H_b"]
    vN = float(v[-1])
    zz = np.linspace(0, N - 1, 200)

    def shape(p):
        return np.where(zz < H, 1 - np.clip(zz / H, 0, 1) ** p, 0.0)
    arrays = dict(z=z, v_trap=v, v_trap_err=pt["v_mean_err"], v_averaged=avg, z_shape=zz,
                  viscous=vN * shape(2.0), bagnold=vN * shape(1.5),
                  linear=vN * np.clip(1 - zz / H, 0, None), H=H, vN=vN, phi_deg=s["phi"])
    table = dict(depth=z, v_trap=v, v_averaged=avg)
    g_avg = float(np.asarray(exact.averaged_velocity_gradient(math.radians(s["phi"]), math.radians(40.0), 1.0)))
    nums = dict(Gamma_averaged=g_avg, Gamma_s_trap=pt["Gamma_s"], H_b_trap=H,
                averaged_rate_formula="Gamma = sqrt(sin(phi_s) sin(phi) / (phi_s rho)) sin(phi_s) / phi_s")
    return arrays, table, dict(numbers=nums, settings=dict(stage=s, run=pt["run"]))


@builder("metastable")
def build_metastable(rep: Reproduction) -> tuple[dict, dict, dict]:
    """Footnote [9]: the state of random starts at low angles (``STATES``: relaxation to rest
    below ~6.5 deg, metastable top-layer states up to 16 deg) and along a decreasing ramp.

    Args:
        rep: the ``Reproduction`` (stage ``metastable``).

    Returns:
        tuple: (arrays, table, info) as ``build``.
    """
    cfg = rep.cfg
    M = rep.stage("metastable")
    r, rr = M["points"], M["ramp"]
    nums = metastable_numbers(r["phis"], r["hops_last"], rr)
    counts = nums.pop("counts")
    ramp_state = classify_top(rr["hops"])
    phi_d1 = math.degrees(float(exact.one_grain_threshold(math.radians(40.0), 1.0, 0.5)))
    arrays = dict(phis=r["phis"], counts=counts, states=np.array(STATES),
                  ramp_phi_deg=rr["phi_deg"], ramp_state=ramp_state, ramp_vN=rr["v"][:, -1],
                  ramp_n_moving=n_moving(rr["hops"]), phi_d1_deg=phi_d1,
                  ramp_H_b=rr["H_b"], ramp_H_s=rr["H_s"], ramp_plateau=plateau_of(rr["H_b"], rr["H_s"]),
                  plateau_m=np.array(PLATEAU_M), plateau_H_b=plateau_depth(np.array(PLATEAU_M)))
    table = dict(phi_deg=r["phis"], **{STATES[i].replace(" ", "_"): counts[:, i] for i in range(len(STATES))})
    nums["one_grain_threshold_deg"] = phi_d1
    return arrays, pad_columns(table), dict(numbers=nums, settings=dict(
        stage=_cfg_echo(cfg["metastable"]), run=r["run"], ramp_run=rr["run"]))


@builder("full_compare")
def build_full_compare(rep: Reproduction) -> tuple[dict, dict, dict]:
    """The full model (Eqs. 3-6) against Eq. (7): one grain exactly, then H_b, phi_d, phi_c
    and profiles along the same descending staircase (``granjax.full.compare.figure_data``).

    Args:
        rep: the ``Reproduction`` (stage ``full_compare``).

    Returns:
        tuple: (arrays, table, info) as ``build``.
    """
    cfg = rep.cfg
    r = rep.stage("full_compare")
    settings = {k: v for k, v in cfg["full_compare"].items() if k != "piles"}
    settings["methods"] = dict(full="event-driven (granjax.full.steady_point_full)",
                               eq7="stickslip (granjax.ramp.steady_point)",
                               protocol="descending staircase, same random starts")
    settings["piles"] = {str(N): _cfg_echo(p) for N, p in cfg["full_compare"]["piles"].items()}
    return dict(r["arrays"]), pad_columns(r["table"]), dict(numbers=r["numbers"], settings=settings)
