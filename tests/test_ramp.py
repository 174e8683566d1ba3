"""The ramp driver (granjax.ramp): the angle schedule, rest below phi_s under an increasing
ramp and the onset at phi_s, steady runs equal to granjax.simulate, restartable ramps.

Tiny piles (N = 3 to 5) and short runs: the whole file takes well under a minute on 2 cores.
"""

import math

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import granjax  # noqa: E402
from granjax import ramp  # noqa: E402


def test_chunk_angles_are_phi0_plus_rate_t_at_chunk_midpoints():
    j = np.arange(10)
    got = ramp.chunk_angles(0.3, 1e-5, 1.0, j)
    assert np.allclose(got, 0.3 + 1e-5 * (j + 0.5), rtol=0, atol=1e-16)


def test_window_angles_follow_rate_times_t_exactly():
    p = granjax.Params.from_degrees(N=3)
    run = granjax.RunSpec(dt=0.01, start="random", seed=1)
    rate = 2e-3
    out = ramp.ramp(p, run, phi_from_deg=20.0, phi_to_deg=26.0, rate=rate, window=4.0,
                    t_prepare=3.0)
    # the mean angle of a window is the schedule phi_from + rate t at the window's midpoint
    want = math.radians(20.0) + rate * out["t"]
    assert np.max(np.abs(np.radians(out["phi_deg"]) - want)) < 1e-12
    assert np.all(np.diff(out["phi_deg"]) > 0)
    assert out["phi_deg"][-1] >= 26.0 - math.degrees(rate * 4.0)
    assert out["t_prepare"] == pytest.approx(3.0)
    # a decreasing ramp: the same rate, the other sign
    down = ramp.ramp(p, run, phi_from_deg=26.0, phi_to_deg=22.0, rate=rate, window=4.0,
                     t_prepare=0.0)
    assert down["rate"] == -rate
    assert np.max(np.abs(np.radians(down["phi_deg"]) - (math.radians(26.0) - rate * down["t"]))) < 1e-12


def test_rest_stays_static_below_phi_s_and_starts_at_phi_s():
    """A pile prepared at rest under an increasing ramp: nothing moves (bit-exact zero
    velocity, every layer held) while phi < phi_s = 40 deg; motion starts in the window that
    contains 40 deg (this fails if the trap bounds are not rebuilt with the angle)."""
    p = granjax.Params.from_degrees(N=5)
    run = granjax.RunSpec(dt=0.01, start="rest")
    rate, window = 1e-3, 5.0
    out = ramp.ramp(p, run, phi_from_deg=36.0, phi_to_deg=42.0, rate=rate, window=window,
                    t_prepare=0.0)
    half = math.degrees(rate * window) / 2
    phi_hi = out["phi_deg"] + half  # angle at each window's end
    below = phi_hi < 40.0
    assert below.sum() >= 10
    assert np.all(out["v"][below] == 0.0)
    assert np.all(out["hops"][below] == 0)
    assert np.all(out["held_frac"][below] == 1.0)
    assert np.all(out["ke"][below] == 0.0)
    moving = np.abs(out["v"][:, -1]) > 1e-9
    first = int(np.argmax(moving))
    assert moving.any()
    # the angle is a staircase on the chunk grid (chunks of 1 time unit): motion starts in
    # the window holding the first chunk above phi_s
    chunk = math.degrees(rate * run.chunk * run.dt)
    first_chunk_above = lambda i: out["phi_deg"][i] + half - chunk / 2  # last chunk's angle
    assert first_chunk_above(first) > 40.0
    assert first_chunk_above(first - 1) <= 40.0
    assert np.all(moving[first + 1:])  # once above phi_s it keeps flowing
    assert out["v"][-1, -1] > 1.0


def test_steady_point_equals_simulate():
    """The sequential engine (phi' = 0) reproduces granjax.simulate (vmapped) to rounding."""
    p = granjax.Params.from_degrees(N=3, phi=24.0)
    run = granjax.RunSpec(dt=0.01, t_transient=3, t_average=6, batches=3, replicas=2, seed=4)
    a = ramp.steady_point(p, run)
    b = granjax.simulate(p, run)
    assert np.max(np.abs(a["v_mean"] - b["v_mean"])) < 1e-10
    assert a["H_b"] == pytest.approx(b["H_b"], rel=1e-10)
    assert a["hops_batches"].shape == (2, 3, 3)


def test_resumed_ramp_gives_the_same_numbers(tmp_path, monkeypatch):
    p = granjax.Params.from_degrees(N=3)
    run = granjax.RunSpec(dt=0.01, seed=2)
    kw = dict(phi_from_deg=30.0, phi_to_deg=24.0, rate=2e-3, window=3.0, t_prepare=2.0)
    full = ramp.ramp(p, run, **kw)
    ck = tmp_path / "ramp.npz"
    saves = {"n": 0}
    real = ramp.save_state

    def interrupted(*a, **k):
        real(*a, **k)
        saves["n"] += 1
        if saves["n"] == 4:
            raise KeyboardInterrupt

    monkeypatch.setattr(ramp, "save_state", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ramp.ramp(p, run, checkpoint=ck, **kw)
    monkeypatch.setattr(ramp, "save_state", real)
    assert ck.exists()
    resumed = ramp.ramp(p, run, checkpoint=ck, resume=True, **kw)
    for k in ("phi_deg", "v", "hops", "H_b", "theta_end"):
        assert np.array_equal(full[k], resumed[k]), k
    # other settings: the checkpoint is refused, not silently mixed in
    with pytest.raises(ValueError, match="other settings"):
        ramp.ramp(p, run, checkpoint=ck, resume=True, **(kw | dict(rate=3e-3)))


@pytest.mark.parametrize("bad, match", [(dict(rate=0.0), "rate"), (dict(window=-1.0), "window"),
                                        (dict(phi_to_deg=95.0), "phi_to")])
def test_bad_ramp_input_names_the_parameter(bad, match):
    p = granjax.Params.from_degrees(N=3)
    kw = dict(phi_from_deg=20.0, phi_to_deg=22.0, rate=1e-3, window=2.0, t_prepare=0.0) | bad
    with pytest.raises(ValueError, match=match):
        ramp.ramp(p, granjax.RunSpec(), **kw)


@pytest.mark.parametrize("method", ["imex", "stickslip"])
def test_a_one_pile_ramp_does_not_depend_on_the_batching_setting(method):
    """``ramp.ramp`` runs one pile in the lax.map layout whatever ``RunSpec.batching`` says
    (under vmap a batch of one rounds differently for imex), so its numbers are the pile's."""
    p = granjax.Params.from_degrees(N=4)
    kw = dict(phi_from_deg=30.0, phi_to_deg=27.0, rate=2e-3, window=4.0, t_prepare=2.0)
    a, b = (ramp.ramp(p, granjax.RunSpec(dt=0.01, seed=1, method=method, batching=lay), **kw)
            for lay in ("map", "vmap"))
    for k in ("v", "theta_end", "omega_end", "hops"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
