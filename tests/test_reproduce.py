"""The figure pipeline (granjax.reproduce, granjax.fits, granjax.figdata, granjax.plots,
`granjax reproduce` / `granjax plot`):
the guideline fit recovers known parameters, every figure is written with its data and JSON on
tiny settings, `plot` redraws from the data alone, bad input exits 2; a run into an earlier
run's folder merges comparison.md and summary.json, Markdown cells are escaped, every drawn
axis has a unit, layer axes integer ticks, no text under a legend or the footer, ramp points
error bars.

Tiny settings (N <= 20, seconds per stage): the file takes well under a minute on 2 cores.
"""

import json
import math
import re

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from granjax import cli, ramp  # noqa: E402
from granjax import reproduce as R  # noqa: E402
from granjax.fits import divergence_model, fit_divergence, fit_points  # noqa: E402

# ------------------------------------------------------------------ the fit of Figs. 9 and 10

def test_fit_recovers_known_alpha_and_phi_c_exactly_without_noise():
    phi = np.arange(14.0, 26.0, 1.0)
    H = divergence_model(phi, 2.5, 28.0)
    assert np.all(np.diff(H) > 0)  # the flow deepens towards the divergence angle
    f = fit_divergence(phi, H)
    assert f["alpha"] == pytest.approx(2.5, rel=1e-6)
    assert f["phi_c"] == pytest.approx(28.0, abs=1e-5)
    assert f["alpha_err"] < 1e-5 and f["phi_c_err"] < 1e-5


def test_fit_recovers_parameters_within_their_error_bars_from_noisy_data():
    rng = np.random.default_rng(3)
    phi = np.arange(14.0, 26.0, 0.5)
    alpha, phi_c = 2.5, 28.0
    H0 = divergence_model(phi, alpha, phi_c)
    sigma = 0.05 * H0
    pulls_a, pulls_c = [], []
    for _ in range(40):
        f = fit_divergence(phi, H0 + sigma * rng.standard_normal(phi.size), sigma)
        pulls_a.append((f["alpha"] - alpha) / f["alpha_err"])
        pulls_c.append((f["phi_c"] - phi_c) / f["phi_c_err"])
    # the quoted errors are honest: pulls have unit spread (loosely), no bias
    for p in (np.array(pulls_a), np.array(pulls_c)):
        assert abs(p.mean()) < 0.6
        assert 0.6 < p.std() < 1.6
    f = fit_divergence(phi, H0 * 1.0, sigma)
    assert f["chi2"] < 1e-12 and f["dof"] == phi.size - 2


def test_fit_points_cut_saturation_and_non_flowing_points():
    phi = np.array([14.0, 16, 18, 20, 22, 24])
    H = np.array([0.0, 3.0, 5.0, 11.0, 21.0, 20.0])  # saturation from 0.6 N = 12
    use = fit_points(phi, H, N=20, flowing=[False, True, True, True, True, True])
    assert use.tolist() == [False, True, True, True, False, False]
    with pytest.raises(ValueError, match="at least 3"):
        fit_divergence([20.0, 21.0], [5.0, 6.0])


# ------------------------------------------------------------------ classification helpers

def test_state_classification_and_moving_block():
    hops = np.array([[0, 0, 0, 0], [0, 0, 0, 5], [0, 0, 3, 0], [0, 0, 2, 7], [4, 0, 0, 0],
                     [0, 0, 1, -1]])
    assert R.classify_top(hops).tolist() == [0, 1, 2, 3, 4, 0]  # single hops: relaxation
    held = np.array([[True, True, False, False], [False] * 4, [True] * 4])
    assert R.moving_block(held).tolist() == [2, 4, 0]


def test_parse_only():
    assert R.parse_only("5, fig6,Hysteresis") == ("fig5", "fig6", "hysteresis")
    assert R.parse_only(None) == R.FIGURES
    with pytest.raises(ValueError, match="--only"):
        R.parse_only("fig99")


# ------------------------------------------------------------------ every figure, tiny settings

@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    summary = R.run(out, quick=True, cfg=R.tiny_config(), progress=False, cmd="test")
    return out, summary


def test_every_figure_is_written_with_its_data_and_json(tiny):
    out, summary = tiny
    assert summary["figures"] == list(R.FIGURES)
    for fig in R.FIGURES:
        d = out / fig
        for f in (f"{fig}.png", "data.npz", "data.csv", "meta.json"):
            assert (d / f).is_file() and (d / f).stat().st_size > 0, (fig, f)
        assert (d / f"{fig}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        meta = json.loads((d / "meta.json").read_text())
        assert meta["figure"] == fig and meta["method"] == "stickslip"
        assert meta["dt"] == 0.01 and meta["seed"] == 0
        for k in ("jax", "numpy", "matplotlib", "python"):
            assert meta["versions"][k]
        assert "commit" in meta["git"]
        assert meta["settings"]
        header = (d / "data.csv").read_text().splitlines()[0].split(",")
        assert len(header) >= 2
    assert (out / "comparison.md").read_text().count("|") > 20
    ramp_meta = json.loads((out / "fig5" / "meta.json").read_text())
    assert ramp_meta["units"]["ramp_rate"] == "rad per time unit"
    assert ramp_meta["settings"]["stage"]["rate"] == R.tiny_config()["ramps"]["rate"]


def test_figure_data_is_physical(tiny):
    out, _ = tiny
    with np.load(out / "fig4" / "data.npz") as f:
        v = f["v"]
        assert np.all(np.diff(v, axis=1) >= -1e-12)  # v_n is a running sum of relative motion
    with np.load(out / "fig5" / "data.npz") as f:
        g = f["one_grain_v"]
        assert np.all(np.isfinite(g[f["one_grain_phi_deg"] > 7.0]))
        assert np.all(np.diff(f["up_phi_deg"]) > 0) and np.all(np.diff(f["down_phi_deg"]) < 0)
    with np.load(out / "hysteresis" / "data.npz") as f:
        # from rest: static (zero velocity) below phi_s, moving at its end above it
        assert np.all(f["rest_vN"][f["rest_phi_deg"] < 39.5] == 0.0)
        assert f["rest_vN"][-1] > 0
        assert 39.5 <= float(f["onset_deg"]) <= 40.5


def _forbid_simulation(monkeypatch, who):
    def boom(*a, **k):
        raise AssertionError(f"{who} must not simulate")

    for name in ("steady_point", "ramp", "advance_windows", "start"):
        monkeypatch.setattr(ramp, name, boom)
    monkeypatch.setattr(R.Reproduction, "stage", boom)


def test_plot_redraws_from_data_without_simulating(tiny, monkeypatch, capsys):
    out, _ = tiny
    _forbid_simulation(monkeypatch, "plot")
    for fig in ("fig3", "fig9", "metastable"):
        png = out / fig / f"{fig}.png"
        png.unlink()
        assert cli.main(["plot", str(out / fig)]) == 0
        assert png.is_file() and png.stat().st_size > 1000
    other = out / "elsewhere.png"
    assert cli.main(["plot", str(out / "fig5"), "--output", str(other)]) == 0
    assert other.is_file()
    capsys.readouterr()


def test_refit_rewrites_the_fits_from_the_data_without_simulating(tiny, monkeypatch, capsys):
    out, _ = tiny
    _forbid_simulation(monkeypatch, "refit")
    (out / "comparison.md").unlink()
    assert cli.main(["reproduce", "--refit", "--out", str(out)]) == 0
    assert (out / "comparison.md").is_file()
    _, arrays, meta = R.load_figure(out / "fig9")
    assert "refit" in meta
    for name in np.asarray(arrays["sets"]).tolist():
        use, fit = R.fit_set(arrays[f"{name}_phis"], arrays[f"{name}_H_b"],
                             arrays[f"{name}_H_b_err"], arrays[f"{name}_flowing"],
                             meta["settings"]["stage"]["N"])
        assert arrays[f"{name}_fit_used"].tolist() == use.tolist()
        assert (meta["numbers"][name]["fit"] is None) == (fit is None)
        if fit:
            assert meta["numbers"][name]["fit"]["phi_c"] == pytest.approx(fit["phi_c"], rel=1e-12)
            assert fit["phi_c"] > np.max(arrays[f"{name}_phis"][use])  # diverges above the data
    capsys.readouterr()


def test_cli_reproduce_quick_one_cheap_figure(tmp_path, capsys):
    out = tmp_path / "rq"
    rc = cli.main(["reproduce", "--quick", "--only", "fig5", "--out", str(out), "--no-progress",
                   "--json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    summary = json.loads(captured.out)
    assert summary["figures"] == ["fig5"] and summary["wall_s"] > 0
    for f in ("fig5.png", "data.npz", "data.csv", "meta.json"):
        assert (out / "fig5" / f).is_file()
    meta = json.loads((out / "fig5" / "meta.json").read_text())
    assert meta["mode"] == "quick" and meta["command"].startswith("granjax reproduce --quick")
    with np.load(out / "fig5" / "data.npz") as f:
        assert f["down_Gamma_s"].size > 10 and np.all(np.isfinite(f["down_Gamma_s"]))
        # the quick ramps span 16-35 deg at 2e-4 rad per time unit
        assert f["down_phi_deg"][0] > 34.0 and f["down_phi_deg"][-1] < 17.0
    assert "granjax reproduce: done" in captured.err


def test_estimate_runs_nothing_and_full_costs_more(capsys):
    assert cli.main(["reproduce", "--estimate", "--json", "--out", "unused"]) == 0
    full = json.loads(capsys.readouterr().out)
    assert cli.main(["reproduce", "--estimate", "--quick", "--json", "--out", "unused"]) == 0
    quick = json.loads(capsys.readouterr().out)
    assert full["estimate_s"] > 20 * quick["estimate_s"]
    assert {r["stage"] for r in full["stages"]} >= {"ramps", "profiles", "metastable"}


@pytest.mark.parametrize("argv, flag", [
    (["reproduce", "--only", "fig99", "--out", "x"], "--only"),
    (["reproduce", "--dt", "-1", "--out", "x"], "--dt"),
    (["reproduce", "--seed", "-3", "--out", "x"], "--seed"),
    (["reproduce", "--quick"], "--out"),
    (["plot", "/nonexistent/fig5"], "DIR/FIG"),  # the argument, as cli.py names it
])
def test_bad_input_exits_2_with_one_line(argv, flag, capsys, tmp_path):
    rc = cli.main(argv)
    err = capsys.readouterr().err
    assert rc == 2
    lines = [l for l in err.splitlines() if l.strip()]
    assert len(lines) == 1 and flag in lines[0], err


def test_full_compare_figure_is_physical_and_redraws(tiny, monkeypatch, capsys):
    # the full model (Eqs. 3-6) against Eq. (7) along the same descending staircase (tiny:
    # N = 4, 30 -> 18 deg, 2 replicas); N = 1 exact on both sides
    from granjax import full
    out, _ = tiny
    _, a, meta = R.load_figure(out / "full_compare")
    N = 4
    piles = meta["numbers"]["piles"][str(N)]
    for name in ("full", "rho1", "rho_paper"):
        H, err = a[f"N{N}_{name}_H_b"], a[f"N{N}_{name}_H_b_err"]
        assert H.shape == (2,) and np.all((H >= 0) & (H <= 4 * N / 3 + 1e-9)), (name, H)  # plug: 4N/3
        assert np.all(np.isfinite(err))  # 2 replicas: standard errors
        v = a[f"N{N}_{name}_v"]
        assert v.shape == (2, N) and np.all(np.isfinite(v))
        assert a[f"N{N}_{name}_flowing"][0]  # 30 deg, just after the random start: flowing
        assert piles[name]["phi_d_flow_deg"] is not None
    # every shock and catch of the full model lost energy; its budget closes per point
    assert np.min(a[f"N{N}_full_min_event_loss"]) >= -1e-12
    assert np.max(np.abs(a[f"N{N}_full_budget"])) <= 1e-8
    assert piles["full"]["max_energy_drift_between_shocks"] <= 1e-8
    # N = 1: the full model's grain (80 % of its kinetic energy lost per shock) is slower than
    # Eq. (7)'s near threshold, and its phi_d is higher: the effective rho exceeds sin^2/phi_s
    one = meta["numbers"]["one_grain"]
    assert a["n1_v_full"][0] < a["n1_v_rho1"][0] < a["n1_v_rho_paper"][0]
    assert one["phi_d_full_deg"] == pytest.approx(math.degrees(full.one_grain_full_threshold(
        math.radians(40.0), 0.5)), rel=1e-12)
    assert one["phi_d_full_deg"] > one["phi_d_rho1_deg"] and one["rho_fit_phi_d"] > one["rho_paper"]
    assert "full_compare" in (out / "comparison.md").read_text()
    # redraws from its data alone
    _forbid_simulation(monkeypatch, "plot")
    monkeypatch.setattr(full, "steady_point_full", lambda *a, **k: (_ for _ in ()).throw(
        AssertionError("plot must not simulate")))
    png = out / "full_compare" / "full_compare.png"
    png.unlink()
    assert cli.main(["plot", str(out / "full_compare")]) == 0
    assert png.is_file() and png.stat().st_size > 1000
    capsys.readouterr()


# ------------------------------------------------------------------ merging, escaping, drawing

def test_reproduce_into_an_earlier_folder_merges_and_reports_unreadable(tiny, tmp_path):
    # two --only subsets into one folder (after the tiny fixture: its compiled stages are warm)
    out = tmp_path / "merged"
    cfg = R.tiny_config()
    R.run(out, quick=True, only="fig3", cfg=cfg, progress=False, cmd="first run")
    s2 = R.run(out, quick=True, only="fig5", cfg=cfg, progress=False, cmd="second run")
    assert s2["figures"] == ["fig5"]  # what this run made
    md = (out / "comparison.md").read_text()
    rows = [l for l in md.splitlines() if l.startswith("| ") and "quantity" not in l]
    assert any("| fig3 |" in r for r in rows) and any("| fig5 |" in r for r in rows)
    assert "`first run`" in md and "`second run`" in md  # both runs named in the header
    js = json.loads((out / "summary.json").read_text())
    assert js["figures_in_folder"] == ["fig3", "fig5"] and js["unreadable"] == {}
    assert js["per_figure"]["fig3"]["numbers"]["moving_layers_top"] is not None
    assert js["per_figure"]["fig5"]["command"] == "second run"
    # a figure folder present but unreadable is reported, not dropped
    (out / "fig4").mkdir()
    (out / "fig4" / "meta.json").write_text("{not json")
    (out / "fig6").mkdir()  # empty
    R.write_reports(out, dict(js), cmd="x", mode="tiny")
    md = (out / "comparison.md").read_text()
    assert "`fig4`" in md and "`fig6`" in md and "unreadable" in md
    js = json.loads((out / "summary.json").read_text())
    assert set(js["unreadable"]) == {"fig4", "fig6"} and js["figures_in_folder"] == ["fig3", "fig5"]


def _unescaped_pipes(line):
    return len(re.findall(r"(?<!\\)\|", line))


def test_markdown_cells_are_escaped():
    assert R.md_cell("a|b\nc\r\nd") == "a\\|b c d"
    metas = {"metastable": dict(mode="tiny", command="granjax | tee\nlog", numbers=dict(
        all_rest_up_to_deg=6.0, one_grain_threshold_deg=6.39, ramp_final_state="a|b\nc",
        states_seen={"4": ["all at rest", "odd|state"]}))}
    md = R.comparison(metas, "", "", unreadable={"fig4": "ValueError: x | y\nz"})
    table = [l for l in md.splitlines() if l.startswith("|")]
    assert len(table) == 4 and all(_unescaped_pipes(l) == 6 for l in table), table
    assert "odd\\|state" in md and "\n" not in md.split("Command: ")[1].split("\n\n")[0]
    assert "\n* `fig4`: ValueError: x | y z" in md
    mixed = R.comparison({"fig4": dict(mode="quick", command="a", numbers=dict(reach_bottom_deg=25.0)),
                          "hysteresis": dict(mode="full", command="b", numbers=dict(onset_from_rest_deg=40.0))})
    assert "(quick and full modes)" in mixed and "| fig4 (quick mode) |" in mixed
    assert "| hysteresis (full mode) |" in mixed and "* `a` (quick mode): fig4" in mixed


_UNIT = re.compile(r"[\[(][^\])]+[\])]")


def _drawn(out, fig):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from granjax import plots

    _, arrays, meta = R.load_figure(out / fig)
    f = plots.FIGURE_DRAWERS[fig](arrays, meta)
    FigureCanvasAgg(f).draw()
    return f, f.canvas.get_renderer()


def _apart(a, b, tol=1.0):
    return (a.x1 <= b.x0 + tol or b.x1 <= a.x0 + tol or a.y1 <= b.y0 + tol or b.y1 <= a.y0 + tol)


def test_every_drawn_axis_has_a_unit_integer_layer_ticks_and_no_text_under_a_legend(tiny):
    out, _ = tiny
    for fig in R.FIGURES:
        f, rend = _drawn(out, fig)
        legends = [ax.get_legend() for ax in f.axes if ax.get_legend()] + list(f.legends)
        boxes = [l.get_window_extent(rend) for l in legends]
        texts = [t for t in [f._suptitle, *f.texts] if t is not None and t.get_text()]
        for ax in f.axes:
            for lab in (ax.get_xlabel(), ax.get_ylabel()):
                assert lab and _UNIT.search(lab), (fig, lab)  # a unit, or "(dimensionless)"
            if ax.get_ylabel().startswith("layer"):
                lo, hi = sorted(ax.get_ylim())
                ticks = [t for t in ax.get_yticks() if lo <= t <= hi]
                assert ticks and all(float(t).is_integer() for t in ticks), (fig, ticks)
            texts += [t for t in (ax.title, ax._left_title, ax._right_title) if t.get_text()]
            axis_boxes = [ax.xaxis.get_tightbbox(rend), ax.yaxis.get_tightbbox(rend)]
            for b in boxes:
                for a in axis_boxes:
                    assert a is None or _apart(a, b), (fig, "axis labels under a legend")
        for t in texts:
            tb = t.get_window_extent(rend)
            for b in boxes:
                assert _apart(tb, b), (fig, t.get_text(), "under a legend")
        footer = f.texts[-1]
        assert footer.get_text().startswith("granjax ")
        fb = footer.get_window_extent(rend)
        for ax in f.axes:  # the provenance footer is below everything (legends included)
            assert _apart(fb, ax.get_tightbbox(rend)), (fig, "footer overlaps", ax.get_title())
        for b in boxes:
            assert _apart(fb, b)


def test_ramp_points_have_error_bars_and_curves_stay_in_the_frame(tiny):
    from matplotlib.container import ErrorbarContainer

    from granjax import plots

    out, _ = tiny
    with np.load(out / "fig6" / "data.npz") as d:
        for tag in ("up", "down"):
            for k in ("H_b", "H_s", "Gamma_b", "Gamma_s", "vN"):
                e = d[f"{tag}_{k}_err"]
                assert e.shape == d[f"{tag}_phi_deg"].shape and np.all(np.isfinite(e) & (e >= 0))
    f, _ = _drawn(out, "fig6")
    ax = f.axes[0]
    bars = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
    assert len(bars) == 4 and all(c.has_yerr for c in bars)  # H_b, H_s, both ramps
    top = ax.get_ylim()[1]
    for line in ax.lines:
        y = np.asarray(line.get_ydata(), float)
        assert np.all(y[np.isfinite(y)] <= top + 1e-9)
    x, y = plots.clip_curve([0.0, 1.0, 2.0, 3.0], [1.0, 3.0, 1.0, np.nan], top=2.0)
    assert x.tolist() == [0.0, 0.5, 1.0, 1.5, 2.0, 3.0]
    assert np.allclose(y[[0, 1, 3, 4]], [1.0, 2.0, 2.0, 1.0]) and np.isnan(y[2]) and np.isnan(y[5])
