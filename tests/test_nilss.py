"""NILSS (granjax.nilss): validated on Lorenz-63, on the one-grain periodic orbit (exact answer),
and checked for consistency on a small pile.

* Lorenz-63 (rho = 28, sigma = 10, beta = 8/3): d<z>/drho ~ 1.01 (the literature value; this
  implementation gives 1.017 +- 0.001 over 8 seeds at T = 200, 1.015-1.020 at T = 50). The
  time-dilation term is ~0.38 of it, so the test also fails if that term is dropped or its sign
  flipped. The leading exponent must be the known 0.906.
* N = 1: a periodic orbit; its only non-neutral direction is stable, so NILSS with m = 1 (and
  m = 0: only the projection along the flow, i.e. the time dilation) must give the exact
  d<v>/dphi and d<v>/drho of the closed-form orbit (``granjax.exact``); measured 0.1 % off at
  T = 50 with 5 segments skipped at each end.
* A pile (N = 8): shapes, finite values, the homogeneous tangents leave every segment
  orthonormal and orthogonal to the flow direction, no tangent on held layers, and the tangent
  of the state map equals central differences of the trajectory.
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from granjax import Params, RunSpec, exact
from granjax.sensitivity import nilss
from granjax.sensitivity import shadowing as sh


def test_lorenz_dz_drho():
    r = nilss.lorenz_gradient(28.0, K=250, m=1, seed=0, skip=5)  # T = 50
    assert r["T"] == pytest.approx(48.0)  # 250 segments of 0.2, 5 skipped at each end
    assert r["grad"] == pytest.approx(1.01, abs=0.03)
    assert r["dilation"] > 0.2  # without it the estimate would be ~0.64
    assert abs(r["tangent"] - 1.01) > 0.2
    assert r["exponents"][0] == pytest.approx(0.906, abs=0.1)
    assert r["mean"] == pytest.approx(23.5, abs=0.5)


def test_kkt_solves_the_constrained_least_squares():
    """solve_kkt against a dense elimination: a_0 free, a_(i+1) = R a_i + b."""
    rng = np.random.default_rng(3)
    K, m, P = 6, 2, 2
    A = rng.standard_normal((K, m, m))
    C = np.einsum("kij,klj->kil", A, A) + np.eye(m)
    d = rng.standard_normal((K, m, P))
    R = rng.standard_normal((K, m, m))
    b = rng.standard_normal((K, m, P))
    a = nilss.solve_kkt(C, d, R, b)
    for p in range(P):
        # a_i = M_i a_0 + c_i; minimise over a_0
        M, c = [np.eye(m)], [np.zeros(m)]
        for i in range(K - 1):
            M.append(R[i] @ M[-1])
            c.append(R[i] @ c[-1] + b[i, :, p])
        H = sum(Mi.T @ Ci @ Mi for Mi, Ci in zip(M, C))
        g = sum(Mi.T @ (Ci @ ci + d[i, :, p]) for i, (Mi, Ci, ci) in enumerate(zip(M, C, c)))
        a0 = np.linalg.solve(H, -g)
        ref = np.stack([Mi @ a0 + ci for Mi, ci in zip(M, c)])
        assert np.allclose(a[:, :, p], ref, rtol=1e-9, atol=1e-9)


@pytest.fixture(scope="module")
def one_grain():
    P = Params.from_degrees(N=1, phi=24.0)
    run = RunSpec(dt=0.01, t_transient=20.0, t_average=0.0, replicas=1, seed=0)
    (state,) = sh.prepare_states(P, run, mothers=1, per_mother=1, spacing=0.0)
    return P, run, state


def test_one_grain_exact_derivative(one_grain):
    """m = 1 (the one direction besides the flow; stable). m = 0, the time dilation alone, gives
    the same to 1e-3 (measured: 0.6723 and 0.6720 against the exact 0.6728 for d<v>/dphi)."""
    P, run, state = one_grain
    m = 1
    rec, _ = nilss.pile_trajectory(P, state, run, ("phi", "rho"), m=m, K=50, dT=1.0, n_samples=5)
    e = nilss.estimate(rec, skip=5)
    v = lambda phi, rho: float(exact.one_grain_mean_velocity(phi, P.phi_s, rho, P.J))
    h = 1e-5
    ex = ((v(P.phi + h, P.rho) - v(P.phi - h, P.rho)) / (2 * h),
          (v(P.phi, P.rho + h) - v(P.phi, P.rho - h)) / (2 * h))
    assert e["J_mean"][0] == pytest.approx(v(P.phi, P.rho), rel=2e-3)
    assert e["dJ"][0, 0] == pytest.approx(ex[0], rel=1e-2)
    assert e["dJ"][1, 0] == pytest.approx(ex[1], rel=1e-2)
    # without skipping the ends the O(1/T) bias is visible (measured ~2.5 % low at T = 50)
    e0 = nilss.estimate(rec, skip=0)
    assert e0["dJ"][0, 0] < 0.99 * ex[0]
    assert rec["R"].shape == (50, 1, 1)
    assert nilss.spectrum(rec)[0] < -0.3  # the orbit attracts (measured -0.81)


class _Spy:
    """Wraps a segment map to keep the tangents it is given."""

    def __init__(self, step):
        self.step, self.seen = step, []

    def first(self, c):
        return self.step.first(c)

    def __call__(self, c, V):
        self.seen.append((np.array(V), self.step.first(c)))
        return self.step(c, V)


def test_pile_consistency():
    P = Params.from_degrees(N=8, phi=26.0)
    run = RunSpec(dt=0.01, t_transient=30.0, t_average=0.0, replicas=1, seed=1)
    (state,) = sh.prepare_states(P, run, mothers=1, per_mother=1, spacing=0.0)
    # N, m, wrt, dT and n_samples those of the benchmark's quick run (test_benchmark_quick_smoke
    # below): one compiled segment for both
    m, K, wrt = 3, 12, ("phi", "rho")
    step = _Spy(nilss.pile_segment(P, run, wrt, dT=1.0, n_samples=5))
    rec, c = nilss.nilss_core(step, state, 16, m, 2, K, seed=0)
    assert rec["C"].shape == (K, m, m) and rec["d"].shape == (K, m, 2)
    assert rec["R"].shape == (K, m, m) and rec["dI"].shape == (K, 2 + m, 8)
    for k in ("C", "d", "R", "b", "xi", "dI", "I", "J"):
        assert np.all(np.isfinite(rec[k])), k
    assert rec["masked"].max() == 0.0  # held layers carry no tangent
    assert rec["n_active"].min() >= 2 * m  # enough free layers for m tangents
    for V, (F, act) in step.seen[1:]:
        W = V[2:]
        assert np.allclose(W @ W.T, np.eye(m), atol=1e-10)
        assert np.allclose(W @ F, 0.0, atol=1e-9 * max(1.0, np.linalg.norm(F)))
        assert np.all(V[:, ~act] == 0.0)
        assert np.allclose(W @ V[:2].T, 0.0, atol=1e-9 * max(1.0, np.abs(V[:2]).max()))
    e = nilss.estimate(rec, skip=1)
    assert e["dJ"].shape == (2, 8) and np.all(np.isfinite(e["dJ"]))
    assert e["J_mean"].sum() > 0.1  # the pile flows
    # the state-map tangent is the derivative of the trajectory (events included)
    free = ~np.asarray(c.st.held)
    rng = np.random.default_rng(0)
    dth = rng.standard_normal(8) * free
    dom = rng.standard_normal(8) * free
    V = np.zeros((2 + m, 16))
    V[2] = np.concatenate([dth, dom])
    seg = lambda cc, Vv: nilss._pile_seg(P, cc, wrt, jnp.asarray(Vv), 5, 20, sh.dynamics(run))
    out = seg(c, V)
    eps = 1e-6
    ends = []
    for s in (1, -1):
        st = c.st
        shifted = eqx.tree_at(lambda x: (x.st.theta, x.st.omega), c,
                              (st.theta + s * eps * dth, st.omega + s * eps * dom))
        o = seg(shifted, np.zeros_like(V))
        ends.append(np.concatenate([np.asarray(o[1])[-1], np.asarray(o[2])[-1]]))
    fd = (ends[0] - ends[1]) / (2 * eps)
    tang = np.concatenate([np.asarray(out[6])[2, -1], np.asarray(out[7])[2, -1]])
    assert np.allclose(tang, fd, rtol=1e-4, atol=1e-5 * max(1.0, np.abs(fd).max()))


def test_benchmark_quick_smoke(tmp_path):
    """``python -m benchmarks.studies.nilss --quick`` keeps working: it writes its page and JSON,
    and the run is complete (a smoke run, not a measurement)."""
    import json

    from benchmarks.studies import nilss as bench

    res = bench.run(True, str(tmp_path))
    assert res["partial"] is False and res["angles"] and res["lorenz"]
    assert (tmp_path / "nilss_quick.md").stat().st_size > 0
    js = json.loads((tmp_path / "nilss_quick.json").read_text())
    assert js["environment"]["x64"] is True
