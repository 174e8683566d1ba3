"""The integrators as objects: one abstract interface, one final class per method.

The driver (``granjax.drivers``) only calls the interface below; it never branches on a method
name. ``RunSpec(method="stickslip")`` and the CLI's ``--method`` are mapped to these classes in
one place, ``METHODS`` (with ``from_method``).

Following equinox's abstract/final pattern: ``AbstractIntegrator`` declares what every method
must do; ``StickSlip``, ``NaiveRK4`` and ``IMEX`` are final. Each is an ``eqx.Module``: its float
fields (the catch tolerances) are pytree leaves, so an integrator goes through ``jit``, ``vmap``
and ``grad`` like the parameters; its string fields are static.

To add an integrator: subclass ``AbstractIntegrator``, implement ``init`` and ``advance`` (and
``end_chunk``, ``after_angle_change``, ``stability_limit`` where the defaults do not fit), and
add it to ``METHODS`` under its ``name``: the CLI, ``RunSpec`` and the tests then know it.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp

from ..system import PileState, System, make_system
from . import imex as imex_mod
from . import naive as naive_mod
from . import stickslip as stickslip_mod
from .events import THETA_CATCH, V_CATCH
from .loops import LOOP_KINDS
from .stability import dt_stability_limit, imex_stability_limit

__all__ = ["AbstractIntegrator", "StickSlip", "NaiveRK4", "IMEX", "METHODS", "from_method"]


class AbstractIntegrator(eqx.Module):
    """What the driver asks of an integrator of Eq. (7).

    Class attributes:
        name: the method's name in ``RunSpec(method=...)``, ``--method`` and the JSON.
        default_layout: how a batch of runs is laid out when ``RunSpec.batching == "auto"``:
            ``"map"`` (``lax.map``: one run after the other) or ``"vmap"``.
    """

    name: ClassVar[str]
    default_layout: ClassVar[str]

    def __check_init__(self):
        # every integrator with a ``loop`` field (a static kind of its while loops)
        loop = getattr(self, "loop", "lax")
        if loop not in LOOP_KINDS:
            raise ValueError(f"loop = {loop!r} must be one of {', '.join(map(repr, LOOP_KINDS))}")

    @abc.abstractmethod
    def init(self, sys: System, theta, omega, held) -> PileState:
        """The state at t = 0.

        Args:
            sys: the derived constants (``granjax.system.make_system``).
            theta: (N,) wrapped angles in [-phi_s, phi_s], rad.
            omega: (N,) theta', rad per time unit.
            held: (N,) bool, layers at rest in their trap (at -phi_s, zero velocity), or
                ``None``: nothing held and no layer resting on its kink (a random start; the
                stick-slip start then compiles no settle loop).
        Returns:
            ``PileState`` at t = 0.
        """

    @abc.abstractmethod
    def advance(self, sys: System, st: PileState, n_steps, dt) -> PileState:
        """``n_steps`` grid steps of ``dt`` (time units) from ``st``; ``n_steps`` a Python int
        or a traced integer.

        Args:
            sys: the derived constants (``granjax.system.make_system``).
            st: the state to advance (from ``init`` or an earlier ``advance`` with the same ``dt``:
                ``st.step`` counts grid steps of it).
            n_steps: number of grid steps, a Python int or a traced integer scalar.
            dt: grid step, time units (d/g)^1/2; a scalar, may be traced.
        Returns:
            ``PileState`` at grid step ``st.step + n_steps``, time t = (st.step + n_steps) dt (for a
            stalled stick-slip run: t where it stalled, with ``stalled`` > 0).
        """

    def end_chunk(self, sys: System, st: PileState) -> PileState:
        """Called by the driver after every chunk (e.g. to refresh a matrix kept by rank-one
        updates). Default: nothing.

        Args:
            sys: the derived constants.
            st: the state at the end of the chunk.
        Returns:
            The (possibly refreshed) ``PileState``; the default returns ``st``.
        """
        del sys
        return st

    def after_angle_change(self, sys: System, st: PileState) -> PileState:
        """Called by the ramps after the incline angle in ``sys`` changed. Default: nothing.

        Args:
            sys: the derived constants at the new angle (new phi and trap bounds).
            st: the state reached at the old angle.
        Returns:
            The ``PileState`` made consistent with ``sys`` (stick-slip: the held set settled); the
            default returns ``st``.
        """
        del sys
        return st

    def stability_limit(self, params, omega0: float) -> float:
        """Estimated largest stable ``dt`` (time units) for concrete ``params``; default:
        explicit RK4's (``granjax.dt_stability_limit``).

        Args:
            params: a ``granjax.Params`` with concrete values (angles in radians).
            omega0: largest |theta'| expected, rad per time unit.
        Returns:
            Python float, time units (d/g)^1/2.
        """
        return dt_stability_limit(params, omega0)

    def energy(self, sys: System, st: PileState):
        """The energy of the state (units m g d): T + U - hop drops, which never increases.
        Default: Eq. (7)'s (``granjax.model.energy``).

        Args:
            sys: the derived constants.
            st: the state (theta, omega and k are read).
        Returns:
            Scalar energy E, units m g d (batched like ``st`` under ``vmap``).
        """
        return sys.energy(st.theta, st.omega, st.k)

    def outputs(self, st: PileState) -> dict:
        """The counters of a finished run beside the driver's common raw entries. Default:
        crossings (``n_hops``), catches and slips of a ``PileState``.

        Args:
            st: the final state.
        Returns:
            Dict of name -> int32 scalar array (``n_hops``, ``n_catches``, ``n_slips``).
        """
        return dict(n_hops=st.n_hops, n_catches=st.n_catches, n_slips=st.n_slips)

    def make_system(self, params, run) -> System:
        """The derived constants for ``params`` (``run.model``: ``"trap"`` or ``"averaged"``),
        built inside ``jit`` so that gradients flow.

        Args:
            params: a ``granjax.Params`` (radians; its float fields may be traced).
            run: a ``granjax.RunSpec`` (only ``run.model`` is read, a static string).
        Returns:
            ``granjax.system.System`` in the default float dtype.
        """
        return make_system(params, trap=run.model == "trap", dtype=jnp.result_type(float))

    def settings(self) -> dict:
        """Every field of the integrator as a plain value, with its ``name``: what fixes its
        numbers (recorded in checkpoints, so that one written with other tolerances is
        refused).

        Returns:
            Dict: ``"name"`` -> the method's name, each string field -> its value, each float field
            (the catch tolerances, rad per time unit and rad) -> a Python float; the fields must be
            concrete (not traced).
        """
        out = {"name": self.name}
        for f in dataclasses.fields(self):
            if f.name == "masked":  # the program for a batch layout, recorded with the layout
                continue
            v = getattr(self, f.name)
            out[f.name] = v if isinstance(v, str) else float(v)
        return out

    def for_layout(self, layout: str) -> "AbstractIntegrator":
        """The integrator's program for a batch laid out as ``layout`` (``"map"`` or
        ``"vmap"``, ``RunSpec.batch_layout``): e.g. the branch-free iteration of ``StickSlip``
        under ``vmap``. Default: ``self``.

        Args:
            layout: ``"map"`` or ``"vmap"``.
        Returns:
            An integrator of the same class, the same numbers to round-off.
        """
        del layout
        return self

    def with_loop(self, kind: str) -> "AbstractIntegrator":
        """The same integrator with its loops of ``kind`` (``granjax.integrators.loops``:
        ``"lax"``, or ``"checkpointed"`` for reverse-mode autodiff); an integrator without a
        ``loop`` field returns itself.

        Args:
            kind: one of ``loops.LOOP_KINDS`` (static).
        Returns:
            An integrator of the same class (``self`` when nothing changes).
        Raises:
            ValueError: if ``kind`` is not one of ``loops.LOOP_KINDS`` (for an integrator with a
                ``loop`` field).
        """
        if not hasattr(self, "loop") or self.loop == kind:
            return self
        return dataclasses.replace(self, loop=kind)


class StickSlip(AbstractIntegrator):
    """The accurate method (default): RK4 on the smooth pieces, located trap crossings, held
    traps with stick-slip (``granjax.integrators.stickslip``). Order 4 between events; a pile
    at rest below phi_s stays exactly at rest.

    Fields:
        v_catch: a layer reaching its trap point with |theta'| <= v_catch (rad per time unit)
            comes to rest there.
        theta_catch: ... or when the force beyond the kink turns it back within an excursion
            theta'^2 / (2 |theta''|) <= theta_catch (rad).
        loop: kind of the event loop (static): ``"lax"`` (forward, fastest) or
            ``"checkpointed"`` (reverse-mode differentiable).
        masked: static bool: the branch-free iteration (every sub-step does the same work, the
            event applied as masked arithmetic; ``stickslip.iterate``), the fast program
            under ``jax.vmap``; False: the branching one, the fast program for one pile. The
            driver picks it from the batch layout (``for_layout``); the two agree to round-off.
    """

    name: ClassVar[str] = "stickslip"
    default_layout: ClassVar[str] = "map"
    v_catch: float | jnp.ndarray = V_CATCH
    theta_catch: float | jnp.ndarray = THETA_CATCH
    loop: str = eqx.field(static=True, default="lax")
    masked: bool = eqx.field(static=True, default=False)

    def init(self, sys, theta, omega, held):
        return stickslip_mod.init_state(sys, theta, omega, held, self.loop)

    def advance(self, sys, st, n_steps, dt):
        return stickslip_mod.advance(sys, st, n_steps, dt, self.v_catch, self.loop,
                                     theta_catch=self.theta_catch, masked=self.masked)

    def for_layout(self, layout):
        # under vmap the masked iteration (the branching one there runs every branch for every
        # member); otherwise the user's choice stands
        return dataclasses.replace(self, masked=True) if layout == "vmap" else self

    def end_chunk(self, sys, st):
        return stickslip_mod.refresh(sys, st, self.loop)

    def after_angle_change(self, sys, st):
        return stickslip_mod.settle(sys, st, self.loop)


def _wrapping_init(sys: System, theta, omega, held, loop: str) -> PileState:
    """The start of the wrapping methods: the stick-slip start (its settle can release held
    layers pushed out of their traps, so a ``rest`` start above phi_s is the same for every
    method), then nothing held and no constrained inverse."""
    st = stickslip_mod.init_state(sys, theta, omega, held, loop)
    return eqx.tree_at(lambda s: (s.held, s.P), st,
                       (jnp.zeros(sys.N, bool), jnp.zeros((sys.N, sys.N), theta.dtype)))


class NaiveRK4(AbstractIntegrator):
    """The design card's baseline: diffrax fixed-step classical RK4
    (``granjax.integrators.rk4_solvers.ClassicalRK4``), angles wrapped after each step
    (``granjax.integrators.naive``). First order at the traps (it integrates across the kink);
    kept for comparisons."""

    name: ClassVar[str] = "naive"
    default_layout: ClassVar[str] = "vmap"
    loop: str = eqx.field(static=True, default="lax")  # of the start's settle only

    def init(self, sys, theta, omega, held):
        return _wrapping_init(sys, theta, omega, held, self.loop)

    def advance(self, sys, st, n_steps, dt):
        return naive_mod.advance(sys, st, n_steps, dt)


class IMEX(AbstractIntegrator):
    """The naive method's re-indexing with the quadratic friction linearly implicit (Strang
    splitting, O(N) shifted solves; ``granjax.integrators.imex``): no friction step limit,
    second order between crossings."""

    name: ClassVar[str] = "imex"
    default_layout: ClassVar[str] = "vmap"
    loop: str = eqx.field(static=True, default="lax")  # of the start's settle only

    def init(self, sys, theta, omega, held):
        return _wrapping_init(sys, theta, omega, held, self.loop)

    def advance(self, sys, st, n_steps, dt):
        return imex_mod.advance(sys, st, n_steps, dt)

    def stability_limit(self, params, omega0):
        del omega0
        return imex_stability_limit(params)


METHODS: dict[str, type[AbstractIntegrator]] = {cls.name: cls for cls in (StickSlip, NaiveRK4, IMEX)}
"""The integrators by name: the one place where ``RunSpec(method=...)`` and ``--method`` are
mapped to classes."""


def from_method(method, *, v_catch=V_CATCH, theta_catch=THETA_CATCH) -> AbstractIntegrator:
    """The integrator object for ``method``: a name of ``METHODS`` (built with the catch
    tolerances where the method has them) or an ``AbstractIntegrator``, returned as it is.

    Args:
        method: a name of ``METHODS`` (``"stickslip"``, ``"naive"``, ``"imex"``) or an
            ``AbstractIntegrator`` instance.
        v_catch: catch velocity, rad per time unit (keyword only; used by ``StickSlip`` only).
        theta_catch: catch excursion, rad (keyword only; used by ``StickSlip`` only).
    Returns:
        The ``AbstractIntegrator`` (``method`` itself when it already is one; the tolerances are
        then ignored).
    Raises:
        ValueError: for an unknown name.
        TypeError: for anything else.
    """
    if isinstance(method, AbstractIntegrator):
        return method
    if isinstance(method, str):
        if method not in METHODS:
            raise ValueError(f"method = {method!r} must be one of "
                             f"{', '.join(map(repr, METHODS))}")
        cls = METHODS[method]
        return cls(v_catch=v_catch, theta_catch=theta_catch) if cls is StickSlip else cls()
    raise TypeError(f"method = {method!r} must be a method name ({', '.join(map(repr, METHODS))}) "
                    f"or a granjax integrator such as granjax.StickSlip()")
