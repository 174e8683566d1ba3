"""Validated, immutable parameters of the layered pile and of a run.

Units: grain diameter d, grain mass m and gravity g are 1, so times are in (d/g)^1/2,
velocities in (g d)^1/2.  Angles are **degrees at the user's edge** (``Params.from_degrees``,
``RunSpec`` durations are plain time units) and **radians inside** (the fields of ``Params``).

``Params`` is an ``equinox.Module``: its float fields are pytree leaves, so one object works
under ``jit``, ``vmap`` (e.g. over ``phi``) and ``grad``; ``N`` is static (it fixes shapes).
Validation runs whenever the values are concrete Python/NumPy numbers; traced values (inside
``jit``/``vmap``/``grad``) are not checked, because they cannot be.
"""

from __future__ import annotations

import math
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .integrators.base import AbstractIntegrator, from_method
from .integrators.events import THETA_CATCH, V_CATCH
from .integrators.stability import dt_stability_limit, imex_stability_limit

__all__ = ["Params", "RunSpec", "REFERENCE", "validate_finite", "check_real", "check_type",
           "dt_stability_limit", "imex_stability_limit", "V_CATCH", "THETA_CATCH"]


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


_NOT_NUMBERS = "USObcmMV"  # numpy dtype kinds: strings, bytes, objects, bools, complex, dates


def check_real(name: str, value, what: str = "a real number") -> None:
    """Raise ``TypeError`` naming ``name`` when ``value`` is not a real number (or an array of
    real numbers): a string such as ``"24"``, ``None``, a bool, a complex number. Traced values
    pass. ``what`` says what it should be (the message's end)."""
    if not _concrete(value):
        return
    try:
        kind = np.asarray(value).dtype.kind
    except Exception:  # e.g. a ragged list
        kind = "O"
    if kind in _NOT_NUMBERS and not (kind == "V" and jnp.issubdtype(
            np.asarray(value).dtype, jnp.floating)):  # bfloat16 and friends are numbers
        shown = repr(value) if len(repr(value)) <= 60 else repr(value)[:57] + "..."
        raise TypeError(f"{name} = {shown} is a {type(value).__name__}: it must be {what}")


def check_type(name: str, value, cls, what: str) -> None:
    """Raise ``TypeError`` naming ``name`` when ``value`` is not an instance of ``cls``:
    ``"{name} must be {what}, not {type}"`` (a dict gets the hint to unpack it)."""
    if isinstance(value, cls):
        return
    hint = (f"; a dict of settings gives one as granjax.{cls.__name__}(**settings)"
            if isinstance(value, dict) else "")
    raise TypeError(f"{name} must be {what}, not {type(value).__name__}{hint}")


def validate_finite(name: str, value, lo=None, hi=None, *, lo_open=False, hi_open=False, unit=""):
    """Raise ``ValueError`` naming ``name``, its value and the allowed range when the value
    is not finite or lies outside [lo, hi] (open ends where asked); ``TypeError`` when it is
    not a real number at all (``check_real``: a string, None, a bool). Traced values pass."""
    if not _concrete(value):
        return
    check_real(name, value, "a real number" + (" in degrees" if unit.strip() == "deg" else
                                               f" ({unit.strip()})" if unit else ""))
    arr = np.asarray(value, dtype=float)
    lo_s = "-inf" if lo is None else f"{lo:g}"
    hi_s = "inf" if hi is None else f"{hi:g}"
    rng = f"{'(' if lo_open or lo is None else '['}{lo_s}, {hi_s}{')' if hi_open or hi is None else ']'}"
    def shown(mask):  # only the offending values
        vals = arr[mask] if arr.ndim else arr
        vals = np.atleast_1d(vals)
        txt = ", ".join(f"{v:g}" for v in vals.tolist())
        return txt if (arr.ndim == 0 or vals.size == 1) else f"[{txt}]"
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} = {shown(~np.isfinite(arr))}{unit} is not finite; allowed range {rng}{unit}")
    bad = np.zeros(arr.shape, bool)
    if lo is not None:
        bad |= (arr <= lo) if lo_open else (arr < lo)
    if hi is not None:
        bad |= (arr >= hi) if hi_open else (arr > hi)
    if np.any(bad):
        raise ValueError(f"{name} = {shown(bad)}{unit} is outside the allowed range {rng}{unit}")


class Params(eqx.Module):
    """Physical parameters of Eq. (7). Angles in **radians**.

    Fields:
        N: number of moving layers (int >= 1; layer 1 lies on the fixed rough bottom, layer N
           is the free surface). Static: it fixes array shapes.
        phi: incline angle, radians, in (-pi/2, pi/2).
        phi_s: static angle, radians, in (0, pi/2); grains of a layer are 2 sin(phi_s) apart.
        rho: restitution (quadratic friction) coefficient, >= 0.
        J: moment of inertia of a grain about its diameter (units m d^2), >= 0.

    Use ``Params.from_degrees(N=50, phi=24.0)`` at the user's edge; defaults are the paper's
    reference case (rho = 1, phi_s = 40 deg, J = 0.5, N = 50).
    """

    N: int = eqx.field(static=True)
    phi: float | jax.Array
    phi_s: float | jax.Array
    rho: float | jax.Array
    J: float | jax.Array

    def __check_init__(self):
        if isinstance(self.N, (str, bytes)) or self.N is None:
            raise TypeError(f"N = {self.N!r} is a {type(self.N).__name__}: it must be an "
                            "integer >= 1 (number of moving layers)")
        for name in ("phi", "phi_s", "rho", "J"):
            check_real(name, getattr(self, name),
                       "a real number in radians" if name.startswith("phi") else "a real number")
        if not isinstance(self.N, (int, np.integer)) or isinstance(self.N, bool) or self.N < 1:
            raise ValueError(f"N = {self.N!r} must be an integer >= 1 (number of moving layers)")
        validate_finite("phi", _deg(self.phi), -90.0, 90.0, lo_open=True, hi_open=True, unit=" deg")
        validate_finite("phi_s", _deg(self.phi_s), 0.0, 90.0, lo_open=True, hi_open=True, unit=" deg")
        validate_finite("rho", self.rho, 0.0, None)
        validate_finite("J", self.J, 0.0, None)

    @classmethod
    def from_degrees(cls, N: int = 50, phi: float = 24.0, phi_s: float = 40.0, rho: float = 1.0,
                     J: float = 0.5) -> "Params":
        """Build from angles in **degrees** (phi, phi_s); the object stores radians.
        ``TypeError`` for a value that is not a number (e.g. ``phi="24"``), ``ValueError`` for
        one out of range."""
        validate_finite("phi", phi, -90.0, 90.0, lo_open=True, hi_open=True, unit=" deg")
        validate_finite("phi_s", phi_s, 0.0, 90.0, lo_open=True, hi_open=True, unit=" deg")
        return cls(N=int(N) if isinstance(N, (int, np.integer)) and not isinstance(N, bool) else N,
                   phi=_rad(phi), phi_s=_rad(phi_s), rho=rho, J=J)

    @property
    def phi_deg(self):
        return _deg(self.phi)

    @property
    def phi_s_deg(self):
        return _deg(self.phi_s)

    def replace(self, **changes) -> "Params":
        """A copy with some fields changed (radians)."""
        fields = dict(N=self.N, phi=self.phi, phi_s=self.phi_s, rho=self.rho, J=self.J)
        fields.update(changes)
        return Params(**fields)


def _deg(x):
    if _concrete(x):
        return np.degrees(np.asarray(x, dtype=float)) if np.ndim(x) else math.degrees(float(x))
    return x * (180.0 / math.pi)


def _rad(x):
    if _concrete(x):
        return np.radians(np.asarray(x, dtype=float)) if np.ndim(x) else math.radians(float(x))
    return x * (math.pi / 180.0)


REFERENCE = dict(N=50, phi=24.0, phi_s=40.0, rho=1.0, J=0.5)
"""The paper's reference case (angles in degrees)."""


Start = Literal["random", "rest"]
Model = Literal["trap", "averaged"]


class RunSpec(eqx.Module):
    """How to run: step, durations, initial condition, method. All static (Python values).

    Fields:
        dt: fixed macro step, time units (d/g)^1/2, > 0 and below the stability limit.
        t_transient: time discarded before averaging (>= 0).
        t_average: averaging window (>= 0).
        start: ``"random"`` (seeded; theta_n ~ U(-phi_s, phi_s), theta'_n ~ -omega0 U(0, 1)) or
            ``"rest"`` (every layer in its trap, zero velocity).
        seed: integer seed of the random start (replica r uses ``fold_in(seed, r)``).
        replicas: number of independent replicas (>= 1).
        method: the integrator: a name of ``granjax.integrators.METHODS`` or an integrator
            object. ``"stickslip"`` (default, ``granjax.StickSlip``: accurate, located
            crossings, held traps), ``"imex"`` (``granjax.IMEX``: the friction linearly
            implicit, angles wrapped like naive; no friction step limit, second order between
            crossings, for large N at a looser accuracy: ``docs/benchmarks/implicit.md``) or
            ``"naive"`` (``granjax.NaiveRK4``: diffrax fixed-step RK4, angles wrapped after each
            step). A name is mapped to its object with ``v_catch`` and ``theta_catch`` below;
            an object carries its own tolerances (then leave those two at their defaults).
        model: ``"trap"`` (Eq. (7)) or ``"averaged"`` (sin(theta - phi) replaced by its mean over
            a cell: no traps; the paper's conclusion).
        omega0: scale of the random initial angular velocities, rad per time unit.
        v_catch, theta_catch: a layer reaching its trap point re-indexes, unless it is
            oscillating about the trap with vanishing amplitude: |theta'| <= v_catch (rad per
            time unit), or the force beyond the kink turns it back within an excursion
            theta'^2 / (2 |theta''|) <= theta_catch (rad). Then it is caught: comes to rest (the
            velocities are projected onto theta'_n = 0 in the kinetic-energy metric; the energy
            removed counts as dissipated). The chain can still push it out (a slip).
        batches: number of batch means over the averaging window (error bars of one run).
        chunk: grid steps per chunk (energy check, P refresh, blow-up check).
        batching: how a batch of runs (angles x parameters x replicas) is laid out:
            ``"vmap"`` (one vectorised program: every event branch runs for every run at every
            sub-step), ``"map"`` (``lax.map``: the runs one after the other in one compiled
            loop, each taking only the branches it needs) or ``"auto"`` (default: ``"map"``
            for stickslip, ``"vmap"`` for naive; chosen by ``python -m benchmarks cost``).
            The numbers do not depend on it beyond rounding.
    """

    dt: float = 0.01
    t_transient: float = 100.0
    t_average: float = 1000.0
    start: str = "random"
    seed: int = 0
    replicas: int = 1
    method: str | AbstractIntegrator = "stickslip"
    model: str = "trap"
    omega0: float = 1.0
    v_catch: float = V_CATCH
    theta_catch: float = THETA_CATCH
    batches: int = 10
    chunk: int = 100
    batching: str = "auto"

    def __check_init__(self):
        validate_finite("dt", self.dt, 0.0, None, lo_open=True)
        validate_finite("t_transient", self.t_transient, 0.0, None)
        validate_finite("t_average", self.t_average, 0.0, None)
        validate_finite("omega0", self.omega0, 0.0, None)
        validate_finite("v_catch", self.v_catch, 0.0, None)
        validate_finite("theta_catch", self.theta_catch, 0.0, 1.0)
        if self.start not in ("random", "rest"):
            raise ValueError(f"start = {self.start!r} must be one of 'random', 'rest'")
        from_method(self.method)  # a known name or an integrator object (else it raises)
        if isinstance(self.method, AbstractIntegrator) and _concrete(self.v_catch) \
                and _concrete(self.theta_catch) \
                and (self.v_catch != V_CATCH or self.theta_catch != THETA_CATCH):
            raise ValueError("v_catch/theta_catch are given twice: with an integrator object as "
                             "method, set the tolerances on the object (e.g. granjax.StickSlip("
                             "v_catch=...)) and leave RunSpec's at their defaults")
        if self.batching not in ("auto", "vmap", "map"):
            raise ValueError(f"batching = {self.batching!r} must be one of 'auto', 'vmap', 'map'")
        if self.model not in ("trap", "averaged"):
            raise ValueError(f"model = {self.model!r} must be one of 'trap', 'averaged'")
        for name in ("replicas", "batches", "chunk", "seed"):
            v = getattr(self, name)
            if isinstance(v, (str, bytes)) or v is None:
                raise TypeError(f"{name} = {v!r} is a {type(v).__name__}: it must be an integer")
        for name in ("replicas", "batches", "chunk"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} = {v!r} must be an integer >= 1")
        if (not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool)
                or not 0 <= self.seed < 2**32):
            raise ValueError(f"seed = {self.seed!r} must be an integer in [0, 2^32)")
        if _concrete(self.dt) and _concrete(self.t_average) and self.t_average > 0 \
                and self.n_steps(self.t_average) == 0:
            # a window that rounds to zero steps would return the statistics of a pile at rest
            raise ValueError(f"t_average = {self.t_average:g} is shorter than half a step (dt = "
                             f"{self.dt:g}): rounded to whole steps, the averaging window holds none; "
                             f"allowed: 0 (no window) or a window of at least one step (>= {self.dt:g})")

    @property
    def integrator(self) -> AbstractIntegrator:
        """The integrator object of ``method`` (a name is built with ``v_catch`` and
        ``theta_catch``)."""
        return from_method(self.method, v_catch=self.v_catch, theta_catch=self.theta_catch)

    @property
    def method_name(self) -> str:
        """The integrator's name (``"stickslip"``, ``"naive"``, ``"imex"``): what the JSON
        records as ``method``."""
        return self.integrator.name

    @property
    def batch_layout(self) -> str:
        """``batching`` with ``"auto"`` resolved by the integrator: ``"map"`` or ``"vmap"``."""
        if self.batching != "auto":
            return self.batching
        return self.integrator.default_layout

    def n_steps(self, duration: float) -> int:
        """Number of dt steps in ``duration`` (rounded to the nearest whole step)."""
        return int(round(duration / self.dt))

    def check_stable(self, params: Params) -> None:
        """Raise ``ValueError`` when dt exceeds the estimated stability limit of the method
        (RK4's for stickslip and naive, ``imex_stability_limit`` for imex)."""
        lim = self.integrator.stability_limit(params, self.omega0)
        if self.dt > lim:
            raise ValueError(
                f"dt = {self.dt:g} is above the estimated stability limit {lim:.4g} for N = {params.N}, "
                f"rho = {float(params.rho):g}, J = {float(params.J):g}; allowed range (0, {lim:.4g}]"
            )
