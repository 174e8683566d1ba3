"""What ``granjax reproduce`` makes and with which settings: the figures, the parameter sets
of Figs. 8-10, the settings of every stage (quick, full, tiny), ``--only`` and the cost
estimate of ``--estimate``.

Angles in degrees, times in time units (d/g)^1/2, ramp rates in rad per time unit.
"""

from __future__ import annotations

import math

import numpy as np

from ..full import compare as full_compare

__all__ = ["FIGURES", "TITLES", "SETS", "SETS_LOW_FULL", "FIG_SETS", "NAIVE_COST_RATIO",
           "COST_S_PER_TU", "FULL_COST_S_PER_TU",
           "COMPILE_S", "grid", "config", "tiny_config", "parse_only", "stages_for",
           "stage_name", "set_phis", "estimate"]

FIGURES = ("fig3", "fig4", "fig5", "fig6", "fig7", "fig8", "fig9", "fig10", "fig11",
           "hysteresis", "metastable", "full_compare")
"""Every figure, in the order they are made."""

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
    "full_compare": full_compare.TITLE,
}
"""The title of each figure (meta.json and the PNG)."""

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
"""Parameter sets of Figs. 8-10 (reference: rho = 1, phi_s = 40 deg, J = 0.5): name ->
(parameters that differ from the reference, angle range (deg) that covers the set's flowing
range and divergence)."""

SETS_LOW_FULL = {"ref": 6.0, "rho2": 8.0, "phis35": 6.0, "phis45": 8.0, "phis50": 10.0,
                 "J0.25": 8.0, "J0.75": 6.0, "J1": 6.0}
"""The lowest angle (deg) of each parameter set's grid in full mode: extended below ``SETS``'s
range down to where the flow stops on the descending staircase (issue 16: phi_d measured, not
the grid's edge; the reference pile keeps >= 3 layers hopping down to ~12 deg on the slow
ramp, and every pile of Eq. (7) at rest below the one-grain threshold, 6.39 deg for the
reference set). ``--quick`` keeps ``SETS``'s ranges."""

FIG_SETS = {"fig8": ("ref", "rho2"), "fig9": ("phis35", "ref", "phis45", "phis50"),
            "fig10": ("J0.25", "ref", "J0.75", "J1")}
"""The parameter sets drawn in each of Figs. 8-10."""


def grid(lo, hi, step):
    """Angles from ``lo`` to ``hi`` inclusive by ``step`` (deg), rounded to 1e-10.

    Args:
        lo, hi, step: deg.

    Returns:
        np.ndarray: (A,) float.
    """
    return np.round(np.arange(lo, hi + 1e-9, step), 10)


def config(quick: bool, dt: float = 0.01, seed: int = 0) -> dict:
    """The settings of every stage (angles in degrees, times in time units, rates in rad per
    time unit).

    Args:
        quick: a smoke test of the pipeline (small N, short averages, coarse angle steps,
            fast ramps); False: the paper's statistics. Quick mode's steady batches at N = 20
            (the N = 20 staircase of Fig. 7, the eight parameter sets, the metastable states:
            4 angles x 2 replicas) all have 8 piles, so they run one compiled program.
        dt: time step (time units).
        seed: random starts.

    Returns:
        dict: mode ("quick" or "full"), dt, seed, and one dict per stage: snapshot, profiles,
        ramps, rest, depth_N, sets, metastable, full_compare (``granjax.full.compare.plan``).
    """
    if quick:
        return dict(
            mode="quick", dt=dt, seed=seed,
            snapshot=dict(N=50, phi=24.0, t_transient=200, t_average=300, replicas=1, batches=6),
            profiles=dict(N=50, phis=grid(16, 34, 3), t_transient=100, t_average=200,
                          replicas=1, batches=4),
            ramps=dict(N=20, rate=2e-4, window=50, t_prepare=200, hi=35.0, lo=16.0,
                       lo_down=16.0, lo_up=16.0, replicas=1, naive_dts=()),
            rest=dict(N=20, phi_from=36.0, phi_to=42.0, rate=2e-4, window=20),
            depth_N=dict(Ns=(10, 20, 30), phis=grid(16, 34, 3), t_transient=100,
                         t_average=200, replicas=1, batches=4),
            sets=dict(N=20, step=3.0, t_transient=100, t_average=200, replicas=1, batches=4),
            metastable=dict(N=20, phis=grid(4, 16, 4), t_transient=100, t_average=100,
                            replicas=2, batches=2, ramp_from=16.0, ramp_to=2.0, rate=2e-4,
                            window=20, t_prepare=200),
            full_compare=full_compare.plan(True),
        )
    return dict(
        mode="full", dt=dt, seed=seed,
        snapshot=dict(N=50, phi=24.0, t_transient=2000, t_average=2000, replicas=4, batches=10),
        profiles=dict(N=50, phis=grid(16, 35, 0.5), t_transient=2000, t_average=1000,
                      replicas=2, batches=10),
        ramps=dict(N=50, rate=1e-5, window=1000, t_prepare=1000, hi=35.0, lo=16.0,
                   lo_down=5.0, lo_up=16.0, replicas=4, naive_dts=(0.05, 0.02, 0.01, 0.005)),
        rest=dict(N=50, phi_from=30.0, phi_to=41.0, rate=1e-5, window=500),
        depth_N=dict(Ns=(10, 20, 30, 40), phis=grid(16, 35, 1), t_transient=2000,
                     t_average=1000, replicas=2, batches=10),
        sets=dict(N=50, step=1.0, t_transient=2000, t_average=1000, replicas=4, batches=10,
                  lows=dict(SETS_LOW_FULL)),
        metastable=dict(N=50, phis=grid(2, 16, 1), t_transient=4000, t_average=1000,
                        replicas=8, batches=4, ramp_from=16.0, ramp_to=2.0, rate=1e-5,
                        window=500, t_prepare=1000),
        full_compare=full_compare.plan(False),
    )


def tiny_config(dt: float = 0.01, seed: int = 0) -> dict:
    """Seconds-long settings of every stage (tests of the pipeline only: meaningless numbers).

    Args:
        dt: time step (time units).
        seed: random starts.

    Returns:
        dict: as ``config``, mode "tiny" (N <= 6, a few time units per point).
    """
    cfg = config(True, dt=dt, seed=seed)
    cfg.update(
        mode="tiny",
        snapshot=dict(N=6, phi=24.0, t_transient=5, t_average=10, replicas=2, batches=2),
        profiles=dict(N=6, phis=grid(16, 34, 9), t_transient=5, t_average=10, replicas=1, batches=2),
        ramps=dict(N=4, rate=2e-3, window=10, t_prepare=5, hi=35.0, lo=16.0, lo_down=12.0,
                   lo_up=16.0, replicas=2, naive_dts=(0.02,)),
        rest=dict(N=4, phi_from=38.0, phi_to=41.0, rate=2e-3, window=5),
        depth_N=dict(Ns=(4,), phis=grid(16, 34, 9), t_transient=5, t_average=10, replicas=1, batches=2),
        sets=dict(N=4, step=6.0, t_transient=5, t_average=10, replicas=1, batches=2),
        metastable=dict(N=4, phis=grid(4, 16, 6), t_transient=5, t_average=10, replicas=2,
                        batches=2, ramp_from=16.0, ramp_to=4.0, rate=2e-3, window=10, t_prepare=5),
        full_compare=dict(cfg["full_compare"], one_grain=(16.0, 40.0, 24.0),
                          piles={4: dict(phis=[30.0, 18.0], t_transient=3.0, t_average=4.0,
                                         replicas=2, batches=2)},
                          profile_phis=[18.0, 30.0]))
    return cfg


def parse_only(text: str | None) -> tuple[str, ...]:
    """The figures named by ``--only``.

    Args:
        text: comma-separated figure names (``fig5``, ``5`` or ``Fig5``), or None (all).

    Returns:
        tuple: figure names of ``FIGURES``, in the order given, without repeats.

    Raises:
        ValueError: an unknown name, or none (the message names --only).
    """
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


def stages_for(figs) -> list:
    """The stages the figures need, in the order first needed.

    Args:
        figs: figure names.

    Returns:
        list: stage keys: "snapshot", "profiles", "depth_N", "ramps", "rest", "metastable",
        "full_compare", or ("set", name) for a parameter set of ``SETS``.
    """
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


def stage_name(stage) -> str:
    """A stage's name in logs, checkpoints and wall times (``set_ref`` for ("set", "ref")).

    Args:
        stage: a stage key (``stages_for``).

    Returns:
        str: the name.
    """
    return stage if isinstance(stage, str) else f"set_{stage[1]}"


def set_phis(cfg: dict, name: str) -> np.ndarray:
    """The angles of parameter set ``name``: its range of ``SETS`` (its lowest angle replaced by
    ``cfg["sets"]["lows"][name]`` when given: ``SETS_LOW_FULL`` in full mode) by
    ``cfg["sets"]["step"]``.

    Args:
        cfg: a ``config`` dict.
        name: a key of ``SETS``.

    Returns:
        np.ndarray: (A,) angles (deg).
    """
    lo, hi = SETS[name][1]
    lo = (cfg["sets"].get("lows") or {}).get(name, lo)
    return grid(lo, hi, cfg["sets"]["step"])


# ------------------------------------------------------------------------ cost estimate

FULL_COST_S_PER_TU = {10: 1.65e-2, 20: 5.0e-2, 50: 0.52}
"""Wall seconds per pile time unit of the full model along the staircases of
``python -m granjax.full.compare`` (one pile at a time, dt = 0.01, compile included; shared
2-core box at load average 6-10, 2026-12-13: 238 s / 14400, 405 s / 8100, 415 s / 800 pile
time units for N = 10, 20, 50; docs/full_model.md sections 5 and 7). Used by --estimate only."""

COST_S_PER_TU = {10: 2.8e-4, 20: 5.0e-4, 30: 7.4e-4, 40: 1.05e-3, 50: 1.53e-3}
"""Wall seconds per simulated time unit of one pile (stickslip, dt = 0.01, one pile at a time,
compile excluded), measured on the project's 2-core box (2026-12-13, commit 8317768,
``granjax.simulate`` at 24 deg, 100 + 200 time units; noisy: load average ~3.5 from other
jobs). Used by --estimate only."""

NAIVE_COST_RATIO = 0.5
"""Wall time of a naive (fixed-step RK4) step over a stick-slip step at N = 50 (``--estimate``
counts a naive ramp at step dt as NAIVE_COST_RATIO x dt_ref / dt stick-slip time units).
Measured on the decreasing ramp 35 -> 5 deg (53 360 time units, dt = 0.01, run at the same time
on the shared 2-core box, 2026-12-18, ``granjax ramp --json`` wall_s): naive 1196 s, stick-slip
2238-2252 s (three seeds): 0.53."""

COMPILE_S = 7.0
"""Wall seconds of compilation counted per stage by --estimate."""


def _full_cost(N: int) -> float:
    """Wall seconds per time unit of one full-model pile (interpolated in log)."""
    Ns = sorted(FULL_COST_S_PER_TU)
    return float(np.exp(np.interp(N, Ns, np.log([FULL_COST_S_PER_TU[n] for n in Ns]))))


def _cost(N: int) -> float:
    """Wall seconds per time unit of one pile of Eq. (7) (``COST_S_PER_TU``, interpolated in
    log)."""
    if N in COST_S_PER_TU:
        return COST_S_PER_TU[N]
    Ns = sorted(COST_S_PER_TU)
    return float(np.exp(np.interp(N, Ns, np.log([COST_S_PER_TU[n] for n in Ns]))))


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
        T_up = math.radians(s["hi"] - s.get("lo_up", s["lo"])) / s["rate"] + s["t_prepare"]
        T_dn = math.radians(s["hi"] - s.get("lo_down", s["lo"])) / s["rate"] + s["t_prepare"]
        R, dts = s.get("replicas", 1), tuple(s.get("naive_dts", ()))
        naive = sum(T_dn * NAIVE_COST_RATIO * cfg["dt"] / dt for dt in dts)
        return [(s["N"], R * T_dn + T_up + naive)], \
            (f"N = {s['N']}, {R} descending ramp(s) of {T_dn:.0f} and one increasing of "
             f"{T_up:.0f} time units" + (f"; naive scheme at dt = {', '.join(f'{d:g}' for d in dts)}"
                                         if dts else ""))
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
        n = len(set_phis(cfg, stage[1]))
        return [(s["N"], n * s["replicas"] * (s["t_transient"] + s["t_average"]))], \
            f"set {stage[1]}: N = {s['N']}, {n} angles"
    raise KeyError(stage)


def estimate(cfg: dict, figs) -> list[dict]:
    """The planned stages of the figures, with their cost (``COST_S_PER_TU``; compilation,
    ``COMPILE_S`` per stage, not included).

    Args:
        cfg: a ``config`` dict.
        figs: figure names.

    Returns:
        list: one dict per stage: stage (name), description, pile_time_units, estimate_s
        (wall seconds on the project's 2-core box).
    """
    rows = []
    for st in stages_for(figs):
        pieces, desc = _plan(cfg, st)
        tu = sum(t for _, t in pieces)
        sec = sum(t * _cost(N) for N, t in pieces)
        rows.append(dict(stage=stage_name(st), description=desc, pile_time_units=tu,
                         estimate_s=sec))
    return rows
