"""The table of the sensitivities: which observables have a gradient, with respect to which
parameters, in which units, and the traceable functions that compute the observables.

Observables (Eq. (8) and Sec. III B), functions of the mean velocity profile v (v_1..v_N,
bottom layer first, in (g d)^1/2): Q = sum v_n, E = sum v_n^2, H_b = 4 Q^2 / (3 E),
v_top = v_N, Gamma_s = v_N - v_(N-1) (v_0 = 0: the fixed bottom) and ``profile`` (v itself).
Their formulas are ``granjax.observables.flow_measures``'s (one definition, NumPy or JAX); a
pile at rest has H_b = 0 with zero gradient (never NaN).

Parameters: phi and phi_s in radians (derivatives per radian), rho and J (m d^2)
dimensionless (derivatives per unit).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from .. import observables
from ..drivers import default_dtype
from ..params import Params

__all__ = ["OBSERVABLES", "ENSEMBLE_OBSERVABLES", "PARAMETERS", "METHODS", "UNITS",
           "flow_measures", "observable_of", "flow_observable", "observable_fns",
           "check_observable", "check_wrt", "as_float", "with_values"]

OBSERVABLES = ("H_b", "Q", "E", "v_top", "Gamma_s", "profile")
"""Observables with a gradient: functions of the mean velocity profile (``profile`` is the
profile itself, shape (N,))."""

ENSEMBLE_OBSERVABLES = ("H_b", "Q", "v_top", "Gamma_s")
"""The scalar flow measures the ensemble estimators of the chaotic pile support (windowed
tangents and finite differences, ``granjax.sensitivity.shadowing``; NILSS,
``granjax.sensitivity.nilss``; methods "windowed" and "fd" of ``gradient``)."""

PARAMETERS = ("phi", "rho", "J", "phi_s")
"""Parameters a gradient is taken with respect to (phi, phi_s in radians)."""

METHODS = ("auto", "periodic", "trajectory", "fd", "windowed", "closed_form")
"""Methods of ``granjax.sensitivity.gradient`` (which to trust when: its module docstring)."""

UNITS = {
    "H_b": "grain diameters (layers)", "Q": "d (g d)^1/2 (sum of layer velocities)",
    "E": "g d (sum of squared layer velocities)", "v_top": "(g d)^1/2",
    "Gamma_s": "(g/d)^1/2 (v_N - v_(N-1))", "profile": "(g d)^1/2 per layer",
    "phi": "per rad", "phi_s": "per rad", "rho": "per unit rho", "J": "per unit J (m d^2)",
}
"""Units of each observable and of a derivative with respect to each parameter."""


# ------------------------------------------------------------------ checks

def check_observable(name: str, allowed=OBSERVABLES) -> None:
    """Refuse an observable name that is not in ``allowed``.

    Args:
        name: the observable's name, e.g. "H_b".
        allowed: the accepted names (default ``OBSERVABLES``; the ensemble estimators pass
            ``ENSEMBLE_OBSERVABLES``).

    Returns:
        None. Raises ``ValueError`` naming the accepted ones otherwise.
    """
    if name not in allowed:
        raise ValueError(f"observable = {name!r} must be one of {', '.join(allowed)}")


def check_wrt(wrt) -> tuple[str, ...]:
    """The parameters a gradient is taken with respect to, checked.

    Args:
        wrt: names from ``PARAMETERS``, a sequence or a comma-separated string ("phi,rho").

    Returns:
        tuple of the names, in the given order. Raises ``ValueError`` for an empty list, an
        unknown name or a name given twice.
    """
    if isinstance(wrt, str):
        wrt = tuple(w.strip() for w in wrt.split(",") if w.strip())
    wrt = tuple(wrt)
    if not wrt:
        raise ValueError(f"wrt = (none) must name at least one of {', '.join(PARAMETERS)}")
    for w in wrt:
        if w not in PARAMETERS:
            raise ValueError(f"wrt = {w!r} must be among {', '.join(PARAMETERS)}")
    if len(set(wrt)) != len(wrt):
        raise ValueError(f"wrt = {','.join(wrt)} names a parameter twice")
    return wrt


# ------------------------------------------------------------------ parameters as traced values

def as_float(params: Params) -> Params:
    """``params`` with every continuous field a JAX array of the default float dtype.

    Args:
        params: ``Params`` (phi, phi_s in radians; rho, J dimensionless; scalars or arrays).

    Returns:
        ``Params`` with the same N and values as ``jax.Array`` (float64 under x64), ready to
        be traced or differentiated.
    """
    c = lambda x: jnp.asarray(x, default_dtype())
    return Params(N=params.N, phi=c(params.phi), phi_s=c(params.phi_s), rho=c(params.rho),
                  J=c(params.J))


def with_values(params: Params, wrt, vals) -> Params:
    """``params`` with the fields named in ``wrt`` set to the (traced) values ``vals``.

    Args:
        params: ``Params`` (radians for the angles).
        wrt: names from ``PARAMETERS``, length P.
        vals: (P,) array (or sequence), vals[i] the new value of wrt[i] (radians for angles).

    Returns:
        the new ``Params``.
    """
    return params.replace(**{w: vals[i] for i, w in enumerate(wrt)})


# ------------------------------------------------------------------ traceable observables

def flow_measures(v) -> dict:
    """Traceable, differentiable flow measures of a mean profile v, bottom first.

    The definitions of ``granjax.observables.flow_measures`` (computed by it, with
    ``jax.numpy``): Q, E, H_b = 4 Q^2 / (3 E) (0 with zero gradient when E = 0),
    Gamma_s = v_N - v_(N-1) (v_0 = 0), with v_top = v_N and profile = v.

    Args:
        v: mean velocity profile (..., N), in (g d)^1/2 (an array or a tracer).

    Returns:
        dict with the ``OBSERVABLES``: ``H_b`` (grain diameters), ``Q`` (d (g d)^1/2),
        ``E`` (g d), ``v_top`` ((g d)^1/2), ``Gamma_s`` ((g/d)^1/2), each of shape (...),
        and ``profile`` (..., N) ((g d)^1/2).
    """
    v = jnp.asarray(v)
    m = observables.flow_measures(v, xp=jnp)
    return dict(H_b=m["H_b"], Q=m["Q"], E=m["E"], v_top=v[..., -1], Gamma_s=m["Gamma_s"],
                profile=v)


def observable_of(name: str, v):
    """One observable of a mean profile v (see ``flow_measures``), traceable.

    Args:
        name: one of ``OBSERVABLES``.
        v: mean velocity profile (..., N), in (g d)^1/2.

    Returns:
        the observable, shape (...) (``profile``: (..., N)), in the units ``UNITS[name]``.
    """
    check_observable(name)
    return flow_measures(v)[name]


def flow_observable(name: str, v):
    """A scalar flow measure of a mean velocity profile, as the ensemble estimators use it.

    Traceable and differentiable: Q = sum v_n, H_b = 4 Q^2 / (3 E) with E = sum v_n^2 (0 for
    a pile at rest, with zero gradient), v_top = v_N, Gamma_s = v_N - v_(N-1) (v_0 = 0); the
    definitions of ``flow_measures``.

    Args:
        name: one of ``ENSEMBLE_OBSERVABLES`` ("H_b", "Q", "v_top", "Gamma_s").
        v: mean velocity profile (N,) (bottom layer first, (g d)^1/2).

    Returns:
        the flow measure, a scalar, in the units ``UNITS[name]``.
    """
    check_observable(name, ENSEMBLE_OBSERVABLES)
    return flow_measures(v)[name]


@functools.lru_cache(maxsize=None)
def observable_fns(name: str):
    """(O, grad_v O) of ``flow_observable(name, .)``, jitted once per name.

    Args:
        name: one of ``ENSEMBLE_OBSERVABLES``.

    Returns:
        a pair of jitted functions of a profile v (N,) ((g d)^1/2): O(v), a scalar in
        ``UNITS[name]``, and its gradient dO/dv (N,) (per (g d)^1/2).
    """
    f = lambda v: flow_observable(name, v)
    return jax.jit(f), jax.jit(jax.grad(f))
