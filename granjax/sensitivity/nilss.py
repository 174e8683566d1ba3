"""Non-intrusive least-squares shadowing (NILSS) of long-time averages, and the Lyapunov spectrum.

Reference: A. Ni and Q. Wang, "Sensitivity analysis on chaotic dynamical systems by
Non-Intrusive Least Squares Shadowing (NILSS)", J. Comput. Phys. 347, 56-77 (2017).

The algorithm (``nilss_core``, generic: any system given as a segment map; ``lorenz_segment``
is the test system, ``pile_gradient`` the granular pile). The horizon [0, T] is cut into K
segments of length dT. On segment i:

* one *inhomogeneous* tangent per parameter, v_i (dv/dt = f_u v + f_p, forward mode), and m
  *homogeneous* tangents W_i (n, m) (dW/dt = f_u W), all carried by one ``jax.jvp`` of the
  segment map (vmapped over the m + P directions, the primal shared);
* at the segment's end the tangents are projected orthogonally to the flow direction f = du/dt
  (the neutral direction: the time dilation), W^perp = Q R (QR), b = Q^T v^perp, and the next
  segment starts from W = Q, v = v^perp - Q b;
* C_i = int W^perp^T W^perp dt and d_i = int W^perp^T v^perp dt (trapezoid over the samples
  inside the segment).

The shadowing direction is v*_i = v_i + W_i a_i with the coefficients a_i minimising
sum_i (1/2 a_i^T C_i a_i + d_i^T a_i) (the L2 norm of v*^perp) under continuity
a_(i+1) = R_(i+1) a_i + b_(i+1): a sparse KKT system (``solve_kkt``; one factorisation, a
right-hand side per parameter). The gradient of the time average of an observable J whose
time integral I(t) = int_0^t J dt the segment map reports (with its tangent):

    d<J>/dp = (1/T) sum_i [delta I_i(v*_i)] - (1/T) sum_i xi*_i (J(t_(i+1)) - <J>)

the first term the tangent of I's increments along v* (it contains int dJ/du v* dt), the second
the time dilation: xi*_i = f^T v*_i / f^T f at the end of segment i, the component along the
flow that the projection removes (a time shift of the shadowing trajectory by -xi*_i).
(Derivation: the shadowing trajectory is u(t) + dp v*(t) at time tau(t), tau' = 1 inside the
segments and tau jumps by -dp xi*_i at t_(i+1); differentiate (1/tau(T)) int J dtau.)

Lyapunov exponents: the same QR iteration, lambda_j = mean_i log|R_i,jj| / dT (``spectrum``),
the exponents of the tangent dynamics with the flow direction projected out (the neutral
exponent is not among them).

The pile (``pile_gradient``). State: (theta, theta') of the free layers (held layers' tangent
components are zero: a held layer sits at its trap with zero velocity; the tangents are masked
to the free layers at every segment boundary); the segment map is
``granjax.sensitivity.shadowing.segment`` (the stick-slip integrator; event times
differentiated, so the saltation at every re-indexing, catch and slip is in the tangent). The
observable integral is the relative displacement x_n (``granjax.model.displacement``), J_n =
dx_n/dt = -cos(theta_n) theta'_n; the mean velocity profile is v = cumsum(<J>) and the flow
measure (H_b, Q, v_top, Gamma_s) follows by the chain rule at the ensemble-mean profile, as in
``windowed_gradient``. An ensemble of independent trajectories gives the error bar (spread /
sqrt(count)).

Measured (``python -m benchmarks.studies.nilss``, docs/benchmarks/nilss*.md): Lorenz-63 d<z>/drho =
1.0171 +- 0.0004 (8 seeds, T = 198; literature ~1.01) and N = 1 within 0.1 % of the closed form,
but at N = 50 (18-22 deg) NILSS is **not** a valid estimator of d<H_b>/dp: the spectrum has an
exponent indistinguishable from zero besides the flow direction (20 deg: 0.69, 0.43, 0.20, 0.08,
-0.004 +- 0.025, ...), the norm of the shadowing coefficients grows with the horizon instead of
staying bounded, single trajectories blow up beyond T ~ 100-400, and where the ensemble mean is
bounded it is O(1) per radian (20 deg: -0.12 +- 0.34 at T = 40) against 75.6 +- 3.9 from the
ensemble FD.

Units: times in (d/g)^1/2, exponents per time unit, derivatives per radian (angles) or per unit
(rho).
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sps
import scipy.sparse.linalg as spsl
from jax import lax

from ..observables import sem
from ..params import Params, RunSpec
from .shadowing import dynamics, raise_if_bad, segment, whole_steps
from .table import ENSEMBLE_OBSERVABLES, as_float, check_observable, check_wrt, observable_fns, with_values

__all__ = ["nilss_core", "solve_kkt", "assemble", "estimate", "spectrum", "lorenz_segment",
           "lorenz_gradient",
           "pile_segment", "pile_trajectory", "pile_gradient", "pile_spectrum"]


# ------------------------------------------------------------------ generic algorithm

def _perp(U, F):
    """U (..., k, n) with the component along F (..., n) removed (rows with F = 0 unchanged),
    and the removed coefficients xi (..., k)."""
    ff = np.sum(F * F, axis=-1)[..., None]
    xi = np.einsum("...kn,...n->...k", U, F) / np.where(ff > 0, ff, 1.0)
    xi = np.where(ff > 0, xi, 0.0)
    return U - xi[..., None] * F[..., None, :], xi


def _orthonormal(seed: int, n: int, m: int, F, active):
    """m random orthonormal columns (n, m) in the active components, orthogonal to F."""
    rng = np.random.default_rng(seed)
    W = rng.standard_normal((m, n)) * active[None]
    W, _ = _perp(W, F)
    Q, _ = np.linalg.qr(W.T)
    return Q


def nilss_core(step, carry, n: int, m: int, P: int, K: int, *, seed: int = 0, progress=None):
    """Run K segments of NILSS.

    ``step(carry, V) -> (carry, out)``: one segment from ``carry`` with the tangents V (P + m, n)
    at its start (rows 0..P-1 the inhomogeneous tangents, one per parameter, rows P.. the
    homogeneous ones); ``out`` a dict of numpy arrays:
    ``U`` (S + 1, P + m, n) the state tangents at the S + 1 samples (start included),
    ``F`` (S + 1, n) the flow direction at the samples, ``h`` the time between samples,
    ``dI`` (P + m, q) the tangents of the observable integral's increment over the segment,
    ``I`` (q,) that increment, ``J`` (q,) the observable at the segment's end,
    ``active`` (n,) bool, the components that carry a tangent at the end (all True for a smooth
    system; the free layers for the pile). ``step.first(carry) -> (F, active)``: the flow
    direction and the active components at a state (for the first segment's random W).

    The first segment starts from v = 0 and m random orthonormal columns orthogonal to f
    (``seed``).

    Args:
        step: the segment map (above).
        carry: the state at the start (whatever ``step`` takes).
        n: dimension of the state's tangent space.
        m: number of homogeneous tangents (0: no shadowing correction).
        P: number of parameters (inhomogeneous tangents).
        K: number of segments.
        seed: seed of the first segment's random homogeneous tangents.
        progress: optional callable, called with the segment index after each segment.

    Returns:
        (records, final carry): the per-segment records, numpy arrays stacked over the K
        segments: ``C`` (K, m, m), ``d`` (K, m, P), ``R`` (K, m, m), ``b`` (K, m, P),
        ``xi`` (K, P + m), ``dI`` (K, P + m, q), ``I`` (K, q), ``J`` (K, q) and the
        diagnostics ``vnorm`` (K, P), ``masked``, ``fnorm``, ``n_active`` (K,); and
        ``h_segment`` (float, the segment's duration, in the system's time unit), for
        ``solve_kkt`` and ``assemble``.
    """
    rec = {k: [] for k in ("C", "d", "R", "b", "xi", "dI", "I", "J", "vnorm", "masked", "fnorm",
                           "n_active")}
    V = np.zeros((P + m, n))
    if m:
        F0, act0 = step.first(carry)
        V[P:] = _orthonormal(seed, n, m, F0, act0).T
    for i in range(K):
        carry, o = step(carry, V)
        act = np.asarray(o["active"], bool)
        U = np.array(o["U"])
        masked = float(np.max(np.abs(U[-1][:, ~act]), initial=0.0))
        U[-1] = U[-1] * act[None]
        Up, xi_all = _perp(U, np.asarray(o["F"]))  # (S + 1, P + m, n)
        S = U.shape[0] - 1
        wts = np.full(S + 1, o["h"])
        wts[0] = wts[-1] = 0.5 * o["h"]
        Wp, vp = Up[:, P:], Up[:, :P]
        rec["C"].append(np.einsum("s,sjn,skn->jk", wts, Wp, Wp))
        rec["d"].append(np.einsum("s,sjn,spn->jp", wts, Wp, vp))  # (m, P)
        rec["xi"].append(xi_all[-1])  # (P + m,)
        rec["dI"].append(np.asarray(o["dI"]))
        rec["I"].append(np.asarray(o["I"]))
        rec["J"].append(np.asarray(o["J"]))
        rec["masked"].append(masked)
        rec["fnorm"].append(float(np.linalg.norm(o["F"][-1])))
        rec["n_active"].append(int(act.sum()))
        end = Up[-1]
        if m:
            Q, R = np.linalg.qr(end[P:].T)  # (n, m), (m, m)
            b = Q.T @ end[:P].T  # (m, P)
            v = end[:P] - (Q @ b).T
            V = np.concatenate([v, Q.T])
        else:
            R, b = np.zeros((0, 0)), np.zeros((0, P))
            V = end[:P].copy()
        rec["R"].append(R)
        rec["b"].append(b)
        rec["vnorm"].append(np.linalg.norm(V[:P], axis=-1))
        if progress is not None:
            progress(i)
    out = {k: np.stack(v) for k, v in rec.items()}
    out["h_segment"] = float(o["h"] * (U.shape[0] - 1))
    return out, carry


def solve_kkt(C, d, R, b):
    """Coefficients a (K, m, P) minimising sum_i (1/2 a_i^T C_i a_i + d_i^T a_i) subject to
    a_(i+1) = R_(i+1) a_i + b_(i+1) (R, b of the QR at the end of segment i; i = 0..K-2):
    the KKT system [[C, B^T], [B, 0]] [a; lambda] = [-d; b], sparse, one solve per parameter.

    Args:
        C: (K, m, m) records of ``nilss_core``.
        d: (K, m, P).
        R: (K, m, m).
        b: (K, m, P).

    Returns:
        a: (K, m, P), the shadowing coefficients (dimensionless; (K, 0, P) when m = 0).
    """
    K, m, _ = C.shape
    P = d.shape[-1]
    if m == 0:
        return np.zeros((K, 0, P))
    na, nl = K * m, (K - 1) * m
    Cb = sps.block_diag(list(C), format="csr")
    rows, cols, vals = [], [], []
    eye = np.eye(m)
    for i in range(K - 1):
        for blk, col in ((-R[i], i), (eye, i + 1)):
            r, c = np.nonzero(np.ones((m, m)))
            rows.append(i * m + r)
            cols.append(col * m + c)
            vals.append(blk[r, c])
    B = sps.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(nl, na))
    A = sps.bmat([[Cb, B.T], [B, None]], format="csc")
    rhs = np.concatenate([-d.reshape(na, P), b[:-1].reshape(nl, P)])
    sol = spsl.splu(A).solve(rhs)
    return sol[:na].reshape(K, m, P)


def assemble(rec, a, skip: int = 0):
    """d<J>/dp (P, q) from the records and the coefficients over the segments skip..K-skip-1
    (the shadowing direction is least well determined near both ends of the horizon: skipping
    a few segments there removes most of the O(1/T) bias), with the two terms apart.

    Args:
        rec: the records of ``nilss_core``.
        a: (K, m, P) coefficients from ``solve_kkt``.
        skip: segments left out at each end (0 <= 2 skip < K).

    Returns:
        (grad (P, q) d<J>/dp, in units of J per unit of each parameter (per radian for angles),
        dict(tangent (P, q), dilation (P, q): the two terms of grad; mean: <J> (q,);
        T: the averaged time)).
    """
    K = rec["I"].shape[0]
    if not 0 <= 2 * skip < K:
        raise ValueError(f"skip = {skip} leaves no segment of the K = {K}")
    sl = slice(skip, K - skip)
    P = a.shape[-1]
    T = (K - 2 * skip) * rec["h_segment"]
    Jbar = rec["I"][sl].sum(0) / T
    dI, a = rec["dI"][sl], a[sl]  # (K', P + m, q), (K', m, P)
    tang = dI[:, :P].sum(0) + np.einsum("kmq,kmp->pq", dI[:, P:], a)  # (P, q)
    xi = rec["xi"][sl, :P] + np.einsum("km,kmp->kp", rec["xi"][sl, P:], a)  # (K', P)
    dil = -np.einsum("kp,kq->pq", xi, rec["J"][sl] - Jbar[None])
    return (tang + dil) / T, dict(tangent=tang / T, dilation=dil / T, mean=Jbar, T=T)


def spectrum(rec) -> np.ndarray:
    """Lyapunov exponents from the QR factors: mean log|R_jj| / dT.

    Args:
        rec: the records of ``nilss_core`` (``R`` (K, m, m), ``h_segment``).

    Returns:
        (m,) array of the exponents, per time unit of the system ((d/g)^-1/2 for the pile),
        largest first as the QR orders them.
    """
    diag = np.abs(np.diagonal(rec["R"], axis1=1, axis2=2))
    return np.log(np.maximum(diag, 1e-300)).mean(0) / rec["h_segment"]


# ------------------------------------------------------------------ Lorenz-63 (validation)

def _lorenz_rhs(u, rho, sigma=10.0, beta=8.0 / 3.0):
    x, y, z = u[0], u[1], u[2]
    return jnp.stack([sigma * (y - x), x * (rho - z) - y, x * y - beta * z])


@eqx.filter_jit
def _lorenz_seg(u0, rho, V, n_samples: int, sub: int, dt: float):
    """RK4 over n_samples * sub steps of dt from u0 (3,), with the integral of z; forward-mode
    tangents V (k, 4) of (u0, rho) (rows: (du0, drho)). Returns the samples of the state
    (S + 1, 3) (start included), the integral, the tangents of the samples (S + 1, k, 3) and of
    the integral (k,)."""

    def f(u, r):
        def one(c, _):
            u, I = c
            g = lambda w: _lorenz_rhs(w, r)
            k1 = g(u)
            k2 = g(u + 0.5 * dt * k1)
            k3 = g(u + 0.5 * dt * k2)
            k4 = g(u + dt * k3)
            # the integral of z by the same stages (RK4 of the augmented system dI/dt = z)
            zs = u[2] + jnp.stack([0.0, 0.5 * dt * k1[2], 0.5 * dt * k2[2], dt * k3[2]])
            return (u + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4),
                    I + dt / 6 * (zs[0] + 2 * zs[1] + 2 * zs[2] + zs[3])), None

        def sample(c, _):
            c, _ = lax.scan(one, c, None, length=sub)
            return c, c[0]

        (_, I), us = lax.scan(sample, (u, jnp.zeros((), u.dtype)), None, length=n_samples)
        return jnp.concatenate([u[None], us]), I

    (us, I), (dus, dI) = jax.vmap(lambda t: jax.jvp(f, (u0, rho), (t[:3], t[3])),
                                  out_axes=((None, None), 0))(V)
    return us, I, jnp.moveaxis(dus, 0, 1), dI


class _LorenzStep:
    """The segment map of Lorenz-63 for ``nilss_core`` (observable: z)."""

    def __init__(self, rho, n_samples, sub, dt):
        self.rho, self.S, self.sub, self.dt = rho, n_samples, sub, dt

    def first(self, u):
        return np.asarray(_lorenz_rhs(u, self.rho)), np.ones(3, bool)

    def __call__(self, u, V):
        tang = np.concatenate([V, np.zeros((V.shape[0], 1))], axis=1)
        tang[0, 3] = 1.0  # one parameter (rho): the first row is the inhomogeneous tangent
        us, I, dus, dI = _lorenz_seg(jnp.asarray(u), jnp.asarray(self.rho), jnp.asarray(tang),
                                     self.S, self.sub, self.dt)
        F = np.asarray(jax.vmap(_lorenz_rhs, (0, None))(us, self.rho))
        us = np.asarray(us)
        return jnp.asarray(us[-1]), dict(U=np.asarray(dus), F=F, h=self.sub * self.dt,
                                         dI=np.asarray(dI)[:, None], I=np.asarray(I)[None],
                                         J=us[-1][2:3], active=np.ones(3, bool))


def lorenz_segment(rho: float = 28.0, *, n_samples: int = 4, sub: int = 10, dt: float = 0.005):
    """The Lorenz-63 segment map (sigma = 10, beta = 8/3), observable z, parameter rho.

    Args:
        rho: the Rayleigh parameter.
        n_samples: samples per segment.
        sub: RK4 steps between two samples.
        dt: RK4 step (Lorenz time units).

    Returns:
        the segment map for ``nilss_core`` (n = 3, P = 1, q = 1): segments of
        n_samples * sub steps of dt.
    """
    return _LorenzStep(float(rho), n_samples, sub, dt)


def lorenz_gradient(rho: float = 28.0, *, K: int = 500, m: int = 1, spinup: float = 20.0,
                    n_samples: int = 4, sub: int = 10, dt: float = 0.005, seed: int = 0,
                    skip: int = 0) -> dict:
    """d<z>/drho of Lorenz-63 by NILSS over T = K * n_samples * sub * dt (after ``spinup``).
    Literature: ~1.01 at rho = 28 (e.g. Ni & Wang 2017).

    Args:
        rho: the Rayleigh parameter.
        K: segments.
        m: homogeneous tangents.
        spinup: time run before the horizon (Lorenz time units).
        n_samples, sub, dt: the segment map (``lorenz_segment``).
        seed: seed of the start (perturbed (1, 1, 25)) and of the random tangents.
        skip: segments left out at each end (``assemble``).

    Returns:
        dict(grad: d<z>/drho, mean: <z>, T: averaged time, tangent, dilation: the two terms
        of grad, exponents: the m Lyapunov exponents (per time unit), vnorm_max: the
        largest inhomogeneous tangent after projection).
    """
    step = lorenz_segment(rho, n_samples=n_samples, sub=sub, dt=dt)
    rng = np.random.default_rng(seed)
    u = jnp.asarray([1.0, 1.0, 25.0] + rng.standard_normal(3))
    n_spin = max(1, int(round(spinup / (n_samples * sub * dt))))
    for _ in range(n_spin):
        u, _ = step(u, np.zeros((1, 3)))
    rec, _ = nilss_core(step, u, 3, m, 1, K, seed=seed)
    a = solve_kkt(rec["C"], rec["d"], rec["R"], rec["b"])
    g, parts = assemble(rec, a, skip)
    return dict(grad=float(g[0, 0]), mean=float(parts["mean"][0]), T=parts["T"],
                tangent=float(parts["tangent"][0, 0]), dilation=float(parts["dilation"][0, 0]),
                exponents=spectrum(rec).tolist(), vnorm_max=float(rec["vnorm"].max()))


# ------------------------------------------------------------------ the pile

@eqx.filter_jit
def _pile_seg(params: Params, c, wrt, V, n_samples: int, sub_steps: int, run: RunSpec):
    """One segment of the pile: n_samples pieces of sub_steps grid steps from the carry c, the
    tangents V (P + m, 2N) of (theta, theta') at the start (masked to the free layers; the first
    P rows also carry a unit tangent of the parameter wrt[p]). Returns the final carry, the
    samples (S + 1) of theta' and theta'' (the flow), the tangents of (theta, theta') at the
    samples, and the displacement increment over the segment with its tangents."""
    N = params.N
    p0 = as_float(params)
    vals0 = jnp.stack([getattr(p0, w) for w in wrt])
    free = ~c.st.held
    V = V * jnp.concatenate([free, free])[None]
    P = len(wrt)
    dvals = jnp.zeros((V.shape[0], P), vals0.dtype).at[jnp.arange(P), jnp.arange(P)].set(1.0)

    def f(th, om, vals):
        st = eqx.tree_at(lambda s: (s.theta, s.omega), c.st, (th, om))
        cc = eqx.tree_at(lambda x: x.st, c, st)
        pp = with_values(p0, wrt, vals)

        def piece(cc, _):
            cc, xs = segment(pp, cc, 1, sub_steps, run)
            return cc, (cc.st.theta, cc.st.omega, cc.st.acc, cc.st.held, xs[0], xs[1])

        cc, (ths, oms, accs, helds, x0s, x1s) = lax.scan(piece, cc, None, length=n_samples)
        return cc, (ths, oms, accs, helds, x1s[-1] - x0s[0])

    def jvp(t):
        return jax.jvp(f, (c.st.theta, c.st.omega, vals0), (t[0][:N], t[0][N:], t[1]))

    (cc, (ths, oms, accs, helds, dx)), (_, (tth, tom, _, _, tdx)) = jax.vmap(
        jvp, out_axes=(None, 0))((V, dvals))
    return cc, ths, oms, accs, helds, dx, tth, tom, tdx, V


class _PileStep:
    """The segment map of the pile for ``nilss_core``: observable the relative displacement
    rates J_n = dx_n/dt = -cos(theta_n) theta'_n (n = 1..N)."""

    def __init__(self, params, wrt, n_samples, sub_steps, run):
        self.params, self.wrt, self.S, self.sub, self.run = params, tuple(wrt), n_samples, sub_steps, run
        self.h = sub_steps * run.dt

    def first(self, c):
        st = c.st
        free = ~np.asarray(st.held)
        F = np.concatenate([np.asarray(st.omega), np.asarray(st.acc)]) * np.concatenate([free, free])
        return F, np.concatenate([free, free])

    def __call__(self, c, V):
        F0 = self.first(c)[0]
        cc, ths, oms, accs, helds, dx, tth, tom, tdx, Vm = _pile_seg(
            self.params, c, self.wrt, jnp.asarray(V), self.S, self.sub, self.run)
        oms, accs, helds = np.asarray(oms), np.asarray(accs), np.asarray(helds)
        free = ~helds  # (S, N)
        F = np.concatenate([F0[None], np.concatenate([oms * free, accs * free], axis=1)])
        U = np.concatenate([np.asarray(Vm)[None],
                            np.concatenate([np.asarray(tth), np.asarray(tom)], axis=2).transpose(1, 0, 2)])
        th_end = np.asarray(ths)[-1]
        J = -np.cos(th_end) * oms[-1]
        return cc, dict(U=U, F=F, h=self.h, dI=np.asarray(tdx), I=np.asarray(dx), J=J,
                        active=np.concatenate([free[-1], free[-1]]))


def pile_segment(params: Params, run: RunSpec, wrt=("phi",), *, dT: float = 1.0,
                 n_samples: int = 5) -> _PileStep:
    """The pile's segment map for ``nilss_core``.

    Args:
        params: ``Params`` (radians), one parameter set.
        run: ``RunSpec`` (dt and the integrator settings).
        wrt: names from ``PARAMETERS`` (the P inhomogeneous tangents; angles per radian).
        dT: segment duration, in (d/g)^1/2 (a multiple of n_samples * dt).
        n_samples: samples inside a segment.

    Returns:
        the segment map (n = 2N: the tangents of theta and theta'; q = N: the displacement
        rates J_n, in (g d)^1/2).
    """
    n = whole_steps(run, dT, "dT")
    if n % n_samples:
        raise ValueError(f"dT = {dT:g} ({n} steps) must be a multiple of n_samples = {n_samples}")
    return _PileStep(params, check_wrt(wrt), n_samples, n // n_samples, dynamics(run))


def _prefix(rec, K: int):
    """The records of the first K segments (a NILSS run of horizon K dT: the forward pass is
    causal, so a prefix is exactly what a shorter run would have recorded)."""
    return {k: (v[:K] if isinstance(v, np.ndarray) else v) for k, v in rec.items()}


def estimate(rec, K: int | None = None, skip: int = 0) -> dict:
    """NILSS estimate from the records of the first K segments (all by default).

    Args:
        rec: the records of ``nilss_core`` / ``pile_trajectory``.
        K: segments used (a prefix: what a shorter run would have recorded); None: all.
        skip: segments left out at each end.

    Returns:
        dict(dJ (P, q): d<J>/dp (per radian for angles, per unit for rho and J), tangent and
        dilation (P, q): its two parts, J_mean (q,): <J>, T: averaged time (in (d/g)^1/2 for
        the pile), a_max: the largest |coefficient|).
    """
    r = rec if K is None else _prefix(rec, K)
    a = solve_kkt(r["C"], r["d"], r["R"], r["b"])
    g, parts = assemble(r, a, skip)
    return dict(dJ=g, tangent=parts["tangent"], dilation=parts["dilation"], J_mean=parts["mean"],
                T=parts["T"], a_max=float(np.abs(a).max()) if a.size else 0.0)


def pile_trajectory(params: Params, state, run: RunSpec, wrt=("phi",), *, m: int, K: int,
                    dT: float = 1.0, n_samples: int = 5, seed: int = 0):
    """NILSS along one pile trajectory from a prepared ``state``: K segments of dT. Returns the
    per-segment records (``nilss_core``; pass them to ``estimate``) and the final state. The
    records also hold, per segment: ``masked`` (largest tangent component on a layer held at
    the segment's end before masking: ~0 if the integrator's tangent respects the traps),
    ``fnorm`` (|f| at the end), ``n_active`` (2 x free layers), ``vnorm`` (inhomogeneous
    tangents after the projection).

    Args:
        params: ``Params`` (radians), one parameter set.
        state: a prepared carry (``granjax.sensitivity.shadowing.prepare_states``).
        run: ``RunSpec`` (dt and the integrator settings).
        wrt: names from ``PARAMETERS``.
        m: homogeneous tangents.
        K: segments.
        dT: segment duration, in (d/g)^1/2.
        n_samples: samples per segment.
        seed: seed of the random homogeneous tangents.

    Returns:
        (records of ``nilss_core`` (n = 2N, q = N), the final carry). Raises
        ``SimulationError`` if the run blows up or stalls.
    """
    step = pile_segment(params, run, wrt, dT=dT, n_samples=n_samples)
    rec, c = nilss_core(step, state, 2 * params.N, m, len(step.wrt), K, seed=seed)
    raise_if_bad(c, params, run, "nilss")
    return rec, c


def pile_spectrum(params: Params, state, run: RunSpec, *, m: int, K: int, dT: float = 1.0,
                  n_samples: int = 1, seed: int = 0) -> dict:
    """The m leading Lyapunov exponents (flow direction projected out) of one pile trajectory
    from ``state`` by the QR iteration of ``nilss_core`` over K segments of dT.

    Args:
        params: ``Params`` (radians), one parameter set.
        state: a prepared carry.
        run: ``RunSpec`` (dt and the integrator settings).
        m: exponents computed.
        K: segments.
        dT: segment duration, in (d/g)^1/2.
        n_samples: samples per segment.
        seed: seed of the random tangents.

    Returns:
        dict(exponents (m,) per (d/g)^1/2, per_segment (K, m) (for error bars), state (the
        final carry), T = K dT, n_active (K,) (2 x free layers at each segment's end)).
    """
    step = pile_segment(params, run, ("phi",), dT=dT, n_samples=n_samples)
    rec, c = nilss_core(step, state, 2 * params.N, m, 1, K, seed=seed)
    raise_if_bad(c, params, run, "pile_spectrum")
    diag = np.log(np.maximum(np.abs(np.diagonal(rec["R"], axis1=1, axis2=2)), 1e-300)) / dT
    return dict(exponents=diag.mean(0), per_segment=diag, state=c, T=K * dT,
                n_active=rec["n_active"])


def _reduce(ests, observable, wrt) -> dict:
    """Ensemble estimate of d<O>/dp from per-trajectory ``estimate`` results: the chain rule at
    the ensemble-mean profile, error = spread over trajectories / sqrt(count)."""
    obs, dobs = observable_fns(observable)
    v_r = np.stack([np.cumsum(e["J_mean"]) for e in ests])  # (R, N)
    v_mean = v_r.mean(0)
    gO = np.asarray(dobs(jnp.asarray(v_mean)))
    per = {k: np.stack([np.cumsum(e[k], axis=-1) @ gO for e in ests]) for k in ("dJ", "tangent", "dilation")}
    vals = [float(obs(jnp.asarray(v))) for v in v_r]
    return dict(
        T=float(ests[0]["T"]), value=float(obs(jnp.asarray(v_mean))), value_err=float(sem(vals)),
        grad={w: float(per["dJ"][:, i].mean()) for i, w in enumerate(wrt)},
        grad_err={w: float(sem(per["dJ"][:, i])) for i, w in enumerate(wrt)},
        per_trajectory=dict(value=vals,
                            grad={w: per["dJ"][:, i].tolist() for i, w in enumerate(wrt)},
                            tangent={w: per["tangent"][:, i].tolist() for i, w in enumerate(wrt)},
                            dilation={w: per["dilation"][:, i].tolist() for i, w in enumerate(wrt)},
                            a_max=[e["a_max"] for e in ests]))


def pile_gradient(params: Params, run: RunSpec, states, observable: str = "H_b", wrt=("phi",), *,
                  m: int, K: int, dT: float = 1.0, n_samples: int = 5, seed: int = 0,
                  skip: int = 0, horizons=(), progress=None) -> dict:
    """NILSS estimate of d<O>/dp for a flow measure O of the mean velocity profile, from an
    ensemble of independent prepared ``states`` (one NILSS trajectory of K segments of dT each).

    Per trajectory r: d<J>/dp (P, N); the profile derivative dv_r/dp = cumsum(d<J>/dp); the
    estimate is grad_v O(v_mean) . mean_r dv_r/dp, its error the standard error of the
    trajectories' grad_v O(v_mean) . dv_r/dp. ``horizons``: segment counts K' < K at which the
    estimate is also given (from the first K' segments of the same runs: ``by_horizon``).
    ``skip`` segments at both ends of each horizon are left out of the averages.

    Args:
        params: ``Params`` (radians), one parameter set.
        run: ``RunSpec`` (dt and the integrator settings).
        states: prepared carries, one per trajectory (``prepare_states``).
        observable: one of ``ENSEMBLE_OBSERVABLES``.
        wrt: names from ``PARAMETERS``.
        m: homogeneous tangents.
        K: segments per trajectory.
        dT: segment duration, in (d/g)^1/2.
        n_samples: samples per segment.
        seed: trajectory r's random tangents use seed + r.
        skip: segments left out at both ends of each horizon.
        horizons: segment counts K' < K also reported (``by_horizon``).
        progress: optional callable (r, elapsed seconds), after each trajectory.

    Returns:
        a dict like ``windowed_gradient``'s: ``value`` (in ``UNITS[observable]``),
        ``value_err``, ``grad``, ``grad_err`` {name: float} (per radian for angles, per unit
        for rho and J), ``T``, ``method`` ("nilss"), ``per_trajectory`` (gradients, tangent
        and time-dilation parts, largest coefficient), ``by_horizon``, ``exponents`` (per
        trajectory, from the QR factors), ``masked_max`` (the largest masked tangent
        component), ``vnorm_max``, ``n_active_mean``, ``wall_s`` and ``states`` (the final
        carries).
    """
    check_observable(observable, ENSEMBLE_OBSERVABLES)
    wrt = check_wrt(wrt)
    t0 = time.perf_counter()
    recs, finals = [], []
    for r, s in enumerate(states):
        rec, c = pile_trajectory(params, s, run, wrt, m=m, K=K, dT=dT, n_samples=n_samples,
                                 seed=seed + r)
        recs.append(rec)
        finals.append(c)
        if progress is not None:
            progress(r, time.perf_counter() - t0)
    wall = time.perf_counter() - t0
    Ks = sorted({int(k) for k in horizons if 2 * skip < int(k) < K} | {K})
    by = [dict(K=k, **_reduce([estimate(rec, k, skip) for rec in recs], observable, wrt)) for k in Ks]
    out = dict(by[-1], method="nilss", observable=observable, wrt=list(wrt), m=int(m), K=int(K),
               dT=float(dT), skip=int(skip), trajectories=len(states), by_horizon=by,
               exponents=[spectrum(rec).tolist() for rec in recs] if m else [],
               masked_max=float(max(rec["masked"].max() for rec in recs)),
               vnorm_max=[float(rec["vnorm"].max()) for rec in recs],
               n_active_mean=[float(rec["n_active"].mean()) for rec in recs],
               wall_s=wall, states=finals)
    return out
