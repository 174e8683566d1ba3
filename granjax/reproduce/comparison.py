"""The paper's numbers beside ours: comparison.md of ``granjax reproduce``, made from the
figures' meta.json ``numbers`` alone (so ``--refit`` can rewrite it without simulating).

A folder may hold figures of several runs (``--only`` subsets, ``--refit``): the header names
every run (command, mode, date) and the figures it made, a row's figure cell names its mode
when the modes differ, and figure folders that could not be read are listed under the table.
Every cell is escaped (``md_cell``) so that a value holding ``|`` or a newline cannot break the
table."""

from __future__ import annotations

import math

__all__ = ["comparison", "md_cell", "md_row"]


def md_cell(x) -> str:
    """A value as the text of one Markdown table cell: newlines become spaces and ``|`` is
    escaped as ``\\|`` (a raw ``|`` would end the cell).

    Args:
        x: any value (``str(x)`` is used).

    Returns:
        str: the cell's text, one line.
    """
    s = str(x).replace("\r\n", " ").replace("\n", " ").replace("\r", " ")
    return s.replace("|", "\\|")


def md_row(cells) -> str:
    """One Markdown table row from cell values, each escaped by ``md_cell``.

    Args:
        cells: the values of the row's cells.

    Returns:
        str: ``| a | b | ... |``.
    """
    return "| " + " | ".join(md_cell(c) for c in cells) + " |"


def _fmt(x, err=None, unit="", prec=3):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    s = f"{x:.{prec}g}"
    if err is not None and isinstance(err, (int, float)) and math.isfinite(err):
        s += f" +- {err:.2g}"
    return s + unit


def comparison(metas: dict, cmd: str = "", mode: str = "", unreadable: dict | None = None) -> str:
    """The paper's stated numbers beside ours, as a markdown table (comparison.md).

    Args:
        metas: ``{figure name: meta dict}`` of the figures in the folder (their ``numbers``,
            and ``mode``, ``command``, ``date`` for the header); rows of figures not there are
            left out.
        cmd: the command, for figures whose meta names none (and for an empty ``metas``).
        mode: "quick", "full" or "tiny", likewise.
        unreadable: ``{folder name: reason}`` of figure folders that could not be read (listed
            under the table), or None.

    Returns:
        str: the markdown text, newline-terminated.
    """
    rows = []
    get = lambda f, *ks: _dig(metas.get(f, {}).get("numbers", {}), ks)
    modes = {f: m.get("mode") or mode for f, m in metas.items()}
    mixed = len(set(modes.values())) > 1

    def row(what, paper, ours, fig, note=""):
        if mixed and fig in modes:
            fig = f"{fig} ({modes[fig]} mode)"
        rows.append(md_row((what, paper, ours, fig, note)))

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
        row("one grain: phi_d of the full model (Eqs. 3-6) vs Eq. (7)",
            "Eq. (7) 'does not change the overall dynamics'",
            f"full {_fmt(one.get('phi_d_full_deg'), unit=' deg')}, "
            f"Eq. (7) rho = 1 {_fmt(one.get('phi_d_rho1_deg'), unit=' deg')}",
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
    runs = {}  # (command, mode) -> (figures, latest date), in the order first met
    for f, m in metas.items():
        key = (m.get("command") or cmd, m.get("mode") or mode)
        figs, date = runs.get(key, ([], ""))
        runs[key] = (figs + [f], max(date, str(m.get("date") or "")))
    if not runs:
        runs[(cmd, mode)] = ([], "")
    title_mode = " and ".join(dict.fromkeys(m for _, m in runs)) or "?"
    head = [f"# Paper vs granjax ({title_mode} mode{'s' if ' and ' in title_mode else ''})", ""]
    if len(runs) == 1:
        (c, _), _ = next(iter(runs.items()))
        head += [f"Command: `{_one_line(c)}`", ""]
    else:
        head += ["Made by several runs (the latest of each figure is kept):", ""]
        head += [f"* `{_one_line(c)}` ({m} mode{', ' + d if d else ''}): {', '.join(figs)}"
                 for (c, m), (figs, d) in runs.items()]
        head += [""]
    head += ["Our numbers come from the accurate stick-slip integrator (float64); the paper used a "
            "fixed-step RK4 whose statistics move with dt (README). Error bars are standard errors "
            "(replicas, else batch means). Quick-mode numbers are a smoke test, not the paper's "
            "statistics.", "",
            "| quantity | paper | ours | figure | note |", "|---|---|---|---|---|"]
    tail = []
    if unreadable:
        tail = ["", "Figure folders present but unreadable (their rows are missing above):", ""]
        tail += [f"* `{name}`: {_one_line(why)}" for name, why in unreadable.items()]
    return "\n".join(head + rows + tail) + "\n"


def _one_line(s) -> str:
    return " ".join(str(s).split())


def _dig(d, ks):
    for k in ks:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d
