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
from ..fits import fit_set, window_err
from .classify import STATES, classify_top, flowing, moving_block, n_moving, phi_d, ramp_stop
from .config import FIG_SETS, SETS
from .stages import Reproduction

__all__ = ["BUILDERS", "builder", "build", "build_fig3", "build_fig4", "build_fig5",
           "build_fig6", "build_fig7", "build_parameter_sets",
           "build_fig11", "build_hysteresis", "build_metastable", "build_full_compare"]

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
    windows (arrays, table) and the ramp settings. Returns (down, up, arrays, table,
    settings)."""
    cfg = rep.cfg
    R = rep.stage("ramps")
    d, u = R["down"], R["up"]
    arrays, table = {}, {}
    for tag, x in (("down", d), ("up", u)):
        for k in ("phi_deg", "H_b", "H_s", "Gamma_b", "Gamma_s", "t"):
            arrays[f"{tag}_{k}"] = x[k]
            table[f"{tag}_{k}"] = x[k]
        arrays[f"{tag}_vN"] = x["v"][:, -1]
        arrays[f"{tag}_n_moving"] = n_moving(x["hops"])
        _window_errors(arrays, table, tag, x)
    table = pad_columns(table)
    settings = dict(stage=cfg["ramps"], run=d["run"], rate_units="rad per time unit",
                    rate_deg=math.degrees(cfg["ramps"]["rate"]))
    return d, u, arrays, table, settings


def _sets_figure(rep, fig):
    """Figs. 8-10: H_b of each parameter set of ``FIG_SETS[fig]`` with the guideline fit."""
    cfg = rep.cfg
    arrays, table, nums = {}, {}, {}
    N = cfg["sets"]["N"]
    names = FIG_SETS[fig]
    for name in names:
        r = rep.stage(("set", name))
        flow = flowing(r)
        use, fit = fit_set(r["phis"], r["H_b"], r["H_b_err"], flow, N)
        arrays[f"{name}_phis"] = r["phis"]
        arrays[f"{name}_H_b"] = r["H_b"]
        arrays[f"{name}_H_b_err"] = r["H_b_err"]
        arrays[f"{name}_fit_used"] = use
        arrays[f"{name}_flowing"] = flow
        if fit:
            arrays[f"{name}_fit"] = np.array([fit["alpha"], fit["alpha_err"], fit["phi_c"], fit["phi_c_err"]])
        table.update({f"{name}_{k}": v for k, v in _sweep_table("", r).items()})
        table[f"{name}_fit_used"] = use.astype(int)
        nums[name] = dict(params=SETS[name][0], fit=fit, phi_d_deg=phi_d(r),
                          finite_depth_range_deg=(fit["phi_c"] - phi_d(r)) if fit else None)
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
    d, u, arrays, table, settings = _ramps_common(rep)
    nums = {}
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
    nums["phi_d_down_deg"] = ramp_stop(d)
    return arrays, table, dict(numbers=nums, settings=settings)


@builder("fig6")
def build_fig6(rep: Reproduction) -> tuple[dict, dict, dict]:
    """Fig. 6: flow depths H_b, H_s along the ramps, the uncoupled trap-depth estimate
    Gamma_s^2 / [1 - cos(phi_s - phi)], and the reversibility of H_b between the ramps.

    Args:
        rep: the ``Reproduction`` (stage ``ramps``).

    Returns:
        tuple: (arrays, table, info) as ``build``.
    """
    cfg = rep.cfg
    d, u, arrays, table, settings = _ramps_common(rep)
    nums = {}
    phis = np.radians(d["phi_deg"])
    est = d["Gamma_s"] ** 2 / (1 - np.cos(math.radians(40.0) - phis))
    arrays["trap_estimate_phi_deg"] = d["phi_deg"]
    arrays["trap_estimate_H"] = est
    lo = np.argmin(np.abs(u["phi_deg"] - cfg["ramps"]["lo"]))
    nums.update(H_b_at_16_up=float(u["H_b"][lo]), H_s_at_16_up=float(u["H_s"][lo]),
                H_b_top_down=float(d["H_b"][0]), phi_top_down=float(d["phi_deg"][0]))
    nums["reversibility"] = _reversibility(d, u)
    nums["phi_d_down_deg"] = ramp_stop(d)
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
    d, u, arrays, table, settings = _ramps_common(rep)
    nums = {}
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
    nums.update(onset_from_rest_deg=onset, onset_window_half_width_deg=half,
                phi_d_down_deg=ramp_stop(d))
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
    st = classify_top(r["hops_last"])  # (A, R)
    counts = np.stack([(st == i).sum(-1) for i in range(len(STATES))], -1)  # (A, 5)
    ramp_state = classify_top(rr["hops"])
    phi_d1 = math.degrees(float(exact.one_grain_threshold(math.radians(40.0), 1.0, 0.5)))
    rest_all = counts[:, 0] == counts.sum(-1)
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
