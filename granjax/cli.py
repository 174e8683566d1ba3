"""Command-line interface: ``granjax simulate``, ``granjax sweep``, ``granjax ramp``,
``granjax reproduce``, ``granjax plot`` and ``granjax grad``.

Angles are in degrees, times in (d/g)^1/2, velocities in (g d)^1/2. Defaults are the paper's
reference case (``granjax.params.REFERENCE``) and ``RunSpec``'s defaults. The CLI runs in
float64 (it calls ``granjax.drivers.enable_x64()``) unless ``--float32`` is given.

Flags and JSON keys are a contract: scripts rely on their exact names.

* ``--json``: stdout holds exactly one JSON object (``Result.to_json()`` for ``simulate``;
  ``{"results": [...], "wall_s", "compile_s", common parameters}`` for ``sweep``); NaN and
  infinities are written as ``null``. Warnings and progress bars go to stderr.
* Exit codes: 0 success, 1 the simulation failed (``SimulationError``: blow-up, stall),
  2 bad input (one line on stderr naming the parameter or flag: a bad value or flag, an output
  or ``--resume`` path that cannot be written, a run that cannot fit in memory
  (``granjax.resources``), a refused checkpoint), 74 the results could not be written (they
  are kept in a ``granjax-results-<time>.json`` fallback file, named on stderr), 130
  interrupted (stderr says how to continue). Every failure mode, its code and message:
  ``docs/cli.md``.
* Before anything runs: the values are validated, every output and ``--resume`` path is
  checked (created if missing, probed for writing), the memory the run needs is estimated
  against the memory available (``granjax.resources.check_fits``) and a ``--devices`` count
  is checked against the machine (``granjax.sharding.max_cpu_devices``).
* ``argparse`` without abbreviations: ``--phi`` is never taken for ``--phi-range``.

The heavy imports (JAX, the simulator) happen only when a command runs, so ``--help`` and
``--version`` are fast.
"""

from __future__ import annotations

import argparse
import contextlib
import difflib
import json
import math
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Sequence, get_args

import jax
import numpy as np

from . import checkpoint, drivers, full, ramp, resources, sharding
from . import reproduce as R
from . import sensitivity as G
from .cache import add_cache_arguments, setup_cache
from .drivers import SimulationError, enable_x64
from .integrators import METHODS
from .params import REFERENCE, Model, Params, RunSpec, Start
from .provenance import granjax_version, jsonable, provenance

__all__ = ["main", "build_parser", "phi_grid", "version"]

PROG = "granjax"

# Option name -> flag, to point from a validation message ("phi_s = 0 deg ...") to the flag.
_FLAGS = {
    "N": "--N", "phi": "--phi", "phi_s": "--phi-s", "rho": "--rho", "J": "--J", "dt": "--dt",
    "t_transient": "--t-transient", "t_average": "--t-average", "seed": "--seed",
    "start": "--start", "method": "--method", "model": "--model", "replicas": "--replicas",
    "omega0": "--omega0", "v_catch": "--v-catch", "batches": "--batches",
    "theta_catch": "--theta-catch",
}


EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_WRITE, EXIT_INTERRUPTED = 0, 1, 2, 74, 130
"""The exit codes (``docs/cli.md``): 74 is sysexits' EX_IOERR."""


class CLIError(Exception):
    """Bad input found by the CLI itself (exit code 2)."""


class OutputError(Exception):
    """The results could not be written where asked (exit code 74); the message says where
    they were kept instead."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``granjax: error: <message>`` and exit code 2; no
    abbreviated flags (``allow_abbrev=False``, sub-parsers too: they are built by this class);
    an unknown flag gets the closest known ones as a hint."""

    def __init__(self, *args, **kwargs):
        kwargs["allow_abbrev"] = False
        super().__init__(*args, **kwargs)

    def _hint(self, message: str) -> str:
        if not message.startswith("unrecognized arguments:"):
            return ""
        known = [o for a in self._actions for o in a.option_strings if o.startswith("--")]
        for word in message.split(":", 1)[1].split():
            flag = word.split("=", 1)[0]
            if flag.startswith("--"):
                close = [k for k in known if k.startswith(flag)] or \
                    difflib.get_close_matches(flag, known, n=2, cutoff=0.6)
                if close:
                    return f"; did you mean {' or '.join(close[:2])}?"
        return ""

    def error(self, message):  # noqa: D102
        message = " ".join(str(message).split())
        self.exit(2, f"{PROG}: error: {message}{self._hint(message)} (see '{self.prog} --help')\n")


# ------------------------------------------------------------------------ version

def version() -> str:
    """granjax's version (``granjax.provenance.granjax_version``)."""
    return granjax_version()


def _version_line() -> str:
    from importlib import metadata

    try:
        jv = metadata.version("jax")
    except metadata.PackageNotFoundError:  # pragma: no cover
        jv = "?"
    return f"{PROG} {version()} (jax {jv}, Python {sys.version.split()[0]})"


# ------------------------------------------------------------------------ parser

def _defaults():
    """Defaults from the library (the paper's reference case and RunSpec), not restated here."""
    return REFERENCE, RunSpec()


def _choices():
    # "full": Eqs. (5)-(6), granjax.full (not a RunSpec model: its own integrator)
    return get_args(Start), tuple(METHODS), get_args(Model) + ("full",)


def _add_pile(p: argparse.ArgumentParser, ref: dict, *, with_phi: bool) -> None:
    """The pile's parameters (simulate, sweep, grad): N, phi (unless a sweep), rho, phi_s, J."""
    g = p.add_argument_group("pile (angles in degrees; defaults: the paper's reference case)")
    g.add_argument("--N", type=int, default=ref["N"], metavar="N",
                   help="number of moving layers, >= 1 (default %(default)s)")
    if with_phi:
        g.add_argument("--phi", type=float, default=ref["phi"], metavar="DEG",
                       help="incline angle in degrees, in (-90, 90) (default %(default)s)")
    g.add_argument("--rho", type=float, default=ref["rho"],
                   help="restitution (quadratic friction) coefficient, >= 0 (default %(default)s)")
    g.add_argument("--phi-s", dest="phi_s", type=float, default=ref["phi_s"], metavar="DEG",
                   help="static angle in degrees, in (0, 90) (default %(default)s)")
    g.add_argument("--J", type=float, default=ref["J"], metavar="J",
                   help="moment of inertia of a grain, units m d^2, >= 0 (default %(default)s)")


def _add_times(g, run) -> None:
    """Step, durations and seed of a run (simulate, sweep, grad)."""
    g.add_argument("--dt", type=float, default=run.dt,
                   help="fixed step, > 0 and below the RK4 stability limit (default %(default)s)")
    g.add_argument("--t-transient", dest="t_transient", type=float, default=run.t_transient,
                   metavar="T", help="time discarded before averaging (default %(default)s)")
    g.add_argument("--t-average", dest="t_average", type=float, default=run.t_average,
                   metavar="T", help="averaging window (default %(default)s)")
    g.add_argument("--seed", type=int, default=run.seed,
                   help="seed of the random start; replica r uses fold_in(seed, r) "
                        "(default %(default)s)")


def _add_omega0_and_catch(g, run) -> None:
    """Initial velocity scale and the stick-slip catch tolerances (simulate, sweep, grad)."""
    g.add_argument("--omega0", type=float, default=run.omega0,
                   help="scale of the random initial angular velocities, rad per time unit "
                        "(default %(default)s)")
    g.add_argument("--v-catch", dest="v_catch", type=float, default=run.v_catch, metavar="V",
                   help="a layer reaching its trap with |theta'| <= V comes to rest "
                        "(default %(default)s)")
    g.add_argument("--theta-catch", dest="theta_catch", type=float,
                   default=run.theta_catch, metavar="A",
                   help="a layer reaching its trap that the force beyond turns back within "
                        "an excursion <= F rad comes to rest (default %(default)s)")


def _add_common(p: argparse.ArgumentParser, *, with_phi: bool) -> None:
    ref, run = _defaults()
    starts, methods, models = _choices()

    _add_pile(p, ref, with_phi=with_phi)

    g = p.add_argument_group("run (times in (d/g)^1/2)")
    _add_times(g, run)
    g.add_argument("--start", choices=starts, default=run.start,
                   help="initial condition (default %(default)s)")
    g.add_argument("--method", choices=methods, default=run.method,
                   help="integrator: located crossings and held traps, plain RK4, or RK4's "
                        "re-indexing with the friction linearly implicit (imex: longer steps at "
                        "large N, looser accuracy, see docs/benchmarks/implicit.md) "
                        "(default %(default)s)")
    g.add_argument("--model", choices=models, default=run.model,
                   help="Eq. (7) with traps, the trap-free averaged model, or the full model of "
                        "Eqs. (5)-(6) (simulate only; rho unused) (default %(default)s)")
    g.add_argument("--replicas", type=int, default=run.replicas, metavar="K",
                   help="independent replicas, >= 1 (default %(default)s)")
    g.add_argument("--batches", type=int, default=run.batches, metavar="B",
                   help="batch means over the averaging window (error bars of one replica) "
                        "(default %(default)s)")
    _add_omega0_and_catch(g, run)

    g.add_argument("--batching", choices=("auto", "vmap", "map"), default=run.batching,
                   help="layout of a batch of runs: lax.map (one after the other), jax.vmap, or "
                        "auto (map for stickslip, vmap for naive) (default %(default)s)")

    g = p.add_argument_group("output")
    g.add_argument("--json", action="store_true",
                   help="write exactly one JSON object on stdout (NaN written as null)")
    g.add_argument("--float32", action="store_true",
                   help="run in float32 (default: float64, the reference precision)")
    g.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="progress bar on stderr (default: when stderr is a terminal and the run "
                        "is long)")


def build_parser() -> argparse.ArgumentParser:
    """The ``granjax`` argument parser (subcommands ``simulate``, ``sweep``, ``reproduce``,
    ``plot``, ``grad``, ``ramp``)."""
    parser = _Parser(
        prog=PROG,
        description="Simulate the layered granular pile of Andreotti & Douady "
                    "(Phys. Rev. E 63, 031305, 2001). Angles in degrees, times in (d/g)^1/2, "
                    "velocities in (g d)^1/2.",
        epilog="Exit codes: 0 ok, 1 simulation failed (blow-up, stall), 2 bad input (a value, "
               "flag or path, a run too large for this machine, a refused checkpoint), 74 the "
               "results could not be written (kept in a fallback file), 130 interrupted. "
               "All of them: docs/cli.md.")
    parser.add_argument("--version", action="version", version=_version_line())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    ps = sub.add_parser("simulate", help="simulate one incline angle",
                        description="Simulate one parameter set and print the mean velocity "
                                    "profile and the flow measures (Eq. (8)).")
    _add_common(ps, with_phi=True)
    ps.add_argument("--resume", default=None, metavar="DIR",
                    help="checkpoint to DIR/batch.npz after every 10 chunks and continue from it "
                         "when present (same numbers as an uninterrupted run; a checkpoint of "
                         "other settings is refused)")
    ps.set_defaults(handler=_cmd_simulate)

    pw = sub.add_parser("sweep", help="simulate a range of incline angles as one compiled batch",
                        description="Simulate every angle of --phi-range as one compiled batch "
                                    "(see --batching).")
    pw.add_argument("--phi-range", dest="phi_range", type=float, nargs=3, required=True,
                    metavar=("START", "STOP", "STEP"),
                    help="angles in degrees: START, START+STEP, ..., up to STOP (included when "
                         "on the grid)")
    _add_common(pw, with_phi=False)
    g = pw.add_argument_group("scale out (docs/big_sweeps.md)")
    g.add_argument("--devices", default="auto", metavar="N|all|auto",
                   help="split the angles x replicas over N devices or all visible ones "
                        "(bit-identical numbers for any N; on CPU, N host devices) (default: "
                        "auto, one CPU device per core, used when there are two or more runs)")
    g.add_argument("--resume", default=None, metavar="DIR",
                   help="checkpoint to DIR/batch.npz after every 10 chunks and continue from it "
                        "when present (same numbers as an uninterrupted run; a checkpoint of "
                        "other settings is refused)")
    pw.set_defaults(handler=_cmd_sweep)

    pr = sub.add_parser(
        "reproduce", help="reproduce the paper's figures (PNG + data + JSON beside each)",
        description="Run the stages the chosen figures need and write DIR/FIG/FIG.png with "
                    "data.npz, data.csv and meta.json beside it, DIR/comparison.md (the paper's "
                    "numbers beside ours) and DIR/summary.json. Ramps change phi at "
                    "+-1e-5 rad per time unit (the paper's rate; --quick: faster).")
    pr.add_argument("--out", default=None, metavar="DIR",
                    help="output directory (required unless --estimate)")
    pr.add_argument("--quick", action="store_true",
                    help="small N where possible, short averages, coarse angle steps, fast ramps "
                         "(a smoke test of the pipeline: minutes, not the paper's statistics)")
    pr.add_argument("--only", metavar="FIG,...", default=None,
                    help="comma-separated figures: fig3 ... fig11, hysteresis, metastable "
                         "(default: all)")
    pr.add_argument("--dt", type=float, default=0.01,
                    help="fixed step, > 0 and below the RK4 stability limit (default %(default)s)")
    pr.add_argument("--seed", type=int, default=0, help="seed of the random starts (default 0)")
    pr.add_argument("--resume", action="store_true",
                    help="continue interrupted ramps and steady sweeps from DIR/.state "
                         "(same numbers as an uninterrupted run)")
    pr.add_argument("--refit", action="store_true",
                    help="recompute the fits of Figs. 8-10 and comparison.md from the data "
                         "already in --out DIR; run no simulation")
    pr.add_argument("--estimate", action="store_true",
                    help="print the stages, their pile time units and an estimated wall time; "
                         "run nothing")
    pr.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                    help="progress bars on stderr (default: on)")
    pr.add_argument("--json", action="store_true",
                    help="write the summary (or the estimate) as one JSON object on stdout")
    pr.set_defaults(handler=_cmd_reproduce)

    pp = sub.add_parser("plot", help="redraw a reproduced figure from its data (no simulation)",
                        description="Redraw DIR/FIG/FIG.png from DIR/FIG/data.npz and meta.json.")
    pp.add_argument("paths", nargs="+", metavar="DIR/FIG", help="figure directories")
    pp.add_argument("--output", metavar="PNG", default=None,
                    help="write the picture here instead of DIR/FIG/FIG.png (one path only)")
    pp.set_defaults(handler=_cmd_plot)
    _add_grad(sub)
    _add_ramp(sub)
    for command in sub.choices.values():  # every subcommand: --no-cache (granjax.cache)
        add_cache_arguments(command)
    parser.commands = dict(sub.choices)  # name -> sub-parser (its flags for an error's hint)
    return parser


def _add_ramp(sub) -> None:
    """The ``ramp`` subcommand: a pile prepared at one angle, then the angle changed at a
    constant rate (granjax.ramp), read window by window (docs/cli.md, "granjax ramp")."""
    ref, run = _defaults()
    starts, methods, models = _choices()
    pm = sub.add_parser(
        "ramp", help="change the angle at a constant rate and read the flow window by window",
        description="Prepare a pile at --from DEG for --t-prepare, then change the angle at "
                    "--rate rad per time unit to --to DEG, averaging over windows of --window "
                    "time units; print each window's depths, hopping layers and footnote [9] "
                    "state, phi_d and phi_stop (definitions: docs/cli.md).")
    _add_pile(pm, ref, with_phi=False)
    g = pm.add_argument_group("ramp (angles in degrees, times in (d/g)^1/2)")
    g.add_argument("--from", dest="phi_from", type=float, required=True, metavar="DEG",
                   help="angle of the preparation and of the ramp's start, in (-90, 90)")
    g.add_argument("--to", dest="phi_to", type=float, required=True, metavar="DEG",
                   help="angle at which the ramp ends, in (-90, 90) (below --from: descending)")
    g.add_argument("--rate", type=float, default=1e-5, metavar="RAD_PER_TIME",
                   help="|dphi/dt| in radians per time unit (the paper's 1e-5 = 5.7e-4 deg "
                        "per time unit; the sign follows --to - --from) (default %(default)s)")
    g.add_argument("--window", type=float, default=1000.0, metavar="T",
                   help="averaging window, time units (whole chunks of 100 steps) "
                        "(default %(default)s)")
    g.add_argument("--t-prepare", dest="t_prepare", type=float, default=1000.0, metavar="T",
                   help="time at the fixed angle --from before the ramp (default %(default)s)")
    g = pm.add_argument_group("run (times in (d/g)^1/2)")
    g.add_argument("--dt", type=float, default=run.dt,
                   help="fixed step, > 0 and below the RK4 stability limit (default %(default)s)")
    g.add_argument("--seed", type=int, default=run.seed,
                   help="seed of the random start (key fold_in(seed, --replica)) "
                        "(default %(default)s)")
    g.add_argument("--replica", type=int, default=0, metavar="R",
                   help="replica index of the random start, >= 0 (default %(default)s)")
    g.add_argument("--start", choices=starts, default=run.start,
                   help="initial condition at --from (default %(default)s)")
    g.add_argument("--method", choices=methods, default=run.method,
                   help="integrator (default %(default)s)")
    g.add_argument("--model", choices=tuple(m for m in models if m != "full"), default=run.model,
                   help="Eq. (7) with traps or the trap-free averaged model (default %(default)s)")
    _add_omega0_and_catch(g, run)
    g.add_argument("--resume", default=None, metavar="DIR",
                   help="checkpoint to DIR/ramp.npz after every window and continue from it "
                        "when present (same numbers as an uninterrupted run; a checkpoint of "
                        "other settings is refused)")
    g = pm.add_argument_group("output")
    g.add_argument("--json", action="store_true",
                   help="write exactly one JSON object on stdout (NaN written as null)")
    g.add_argument("--float32", action="store_true",
                   help="run in float32 (default: float64, the reference precision)")
    g.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="progress bar on stderr (default: when stderr is a terminal)")
    pm.set_defaults(handler=_cmd_ramp)


def _add_grad(sub) -> None:
    """The ``grad`` subcommand: value and gradient of a flow measure (granjax.sensitivity)."""
    ref, run = _defaults()
    pg = sub.add_parser(
        "grad", help="gradient of a flow measure with respect to the parameters",
        description="Value and gradient of H_b, Q, v_top or Gamma_s with respect to phi, rho, J, "
                    "phi_s (granjax.sensitivity; which gradient to trust when: "
                    "docs/sensitivities.md). Derivatives per radian for angles, although the "
                    "angles are given in degrees.")
    _add_pile(pg, ref, with_phi=True)
    g = pg.add_argument_group("run (times in (d/g)^1/2)")
    _add_times(g, run)
    g.add_argument("--replicas", type=int, default=run.replicas, metavar="K",
                   help="independent replicas, >= 1; their spread gives grad_err "
                        "(default %(default)s)")
    g.add_argument("--batches", type=int, default=run.batches, metavar="B",
                   help="batch means of one replica (trajectory method's grad_err) "
                        "(default %(default)s)")
    _add_omega0_and_catch(g, run)
    g = pg.add_argument_group("gradient")
    g.add_argument("--observable", choices=("H_b", "Q", "v_top", "Gamma_s"), default="H_b",
                   help="flow measure (Eq. (8); v_top = v_N) (default %(default)s)")
    g.add_argument("--wrt", default="phi,rho,J,phi_s", metavar="P,...",
                   help="comma-separated parameters among phi, rho, J, phi_s "
                        "(default %(default)s)")
    g.add_argument("--method", choices=("auto", "periodic", "trajectory", "fd", "windowed",
                                        "closed_form"), default="auto",
                   help="periodic: whole periods of the one-grain orbit (exact; N = 1); "
                        "trajectory: autodiff of a fixed window (short horizons only: for a "
                        "chaotic pile NOT the gradient of the average); fd: central finite "
                        "differences of the ensemble mean, common random numbers, read over "
                        "the second half of --t-average (the chaotic pile's stationary "
                        "gradient; needs long runs); windowed: ensemble of windowed tangents "
                        "(the short-horizon response only, not the stationary gradient); "
                        "closed_form: granjax.exact (N = 1). auto: periodic for N = 1, fd "
                        "otherwise (default %(default)s)")
    g.add_argument("--mode", choices=("auto", "forward", "reverse"), default="auto",
                   help="jax.jacfwd or jax.jacrev (checkpointed, memory flat in T); auto: "
                        "forward (at most 4 parameters) (default %(default)s)")
    g.add_argument("--integrator", choices=("stickslip", "naive"), default="stickslip",
                   help="integrator of the trajectory method; naive (fixed-step RK4) misses "
                        "the saltation term at the traps (default %(default)s)")
    g.add_argument("--start", choices=("random", "rest"), default=run.start,
                   help="initial condition of the trajectory method (default %(default)s)")
    g = pg.add_argument_group("output")
    g.add_argument("--json", action="store_true",
                   help='one JSON object: {"value", "grad", "grad_err", "units", ...}')
    pg.set_defaults(handler=_cmd_grad)


# ------------------------------------------------------------------------ helpers

def phi_grid(start: float, stop: float, step: float):
    """Angles start, start + step, ..., up to stop (included when within 1e-9 step of the
    grid). Raises ``CLIError`` naming --phi-range for a non-finite value, step <= 0 or an
    empty range."""
    vals = (start, stop, step)
    if not all(math.isfinite(v) for v in vals):
        raise CLIError(f"phi-range = {start:g} {stop:g} {step:g} must be finite numbers "
                       f"(--phi-range START STOP STEP)")
    if step <= 0:
        raise CLIError(f"phi-range STEP = {step:g} must be > 0 (--phi-range START STOP STEP)")
    if stop < start - 1e-9 * step:
        raise CLIError(f"phi-range {start:g} {stop:g} {step:g} is empty: STOP < START "
                       f"(--phi-range START STOP STEP)")
    n = int(math.floor((stop - start) / step + 1e-9)) + 1
    if n > 100_000:
        raise CLIError(f"phi-range {start:g} {stop:g} {step:g} has {n} angles; at most 100000")
    return np.round(start + step * np.arange(n), 10)


def _build(args, phi=None):
    """Params and RunSpec from the parsed options; their validation raises ValueError."""
    params = Params.from_degrees(N=args.N, phi=args.phi if phi is None else phi,
                                 phi_s=args.phi_s, rho=args.rho, J=args.J)
    run = RunSpec(dt=args.dt, t_transient=args.t_transient, t_average=args.t_average,
                  start=args.start, seed=args.seed, replicas=args.replicas, method=args.method,
                  model="trap" if args.model == "full" else args.model, omega0=args.omega0,
                  v_catch=args.v_catch,
                  theta_catch=args.theta_catch, batches=args.batches, batching=args.batching)
    return params, run


def _with_flag(msg: str, command: str | None = None) -> str:
    """Append the flag of the parameter a validation message starts with."""
    msg = " ".join(str(msg).split())
    name = msg.split(" ", 1)[0]
    flag = "--phi-range" if (command == "sweep" and name == "phi") else _FLAGS.get(name)
    return f"{msg} ({flag})" if flag else msg


# ------------------------------------------------------------------------ paths and output

def _problem(e: OSError) -> str:
    return e.strerror or type(e).__name__


def _make_folders(p: Path, created: list) -> None:
    """Create the missing folders of ``p`` (outermost first), appending each to ``created``."""
    missing = []
    q = p
    while not os.path.lexists(q) and q != q.parent:
        missing.append(q)
        q = q.parent
    if not q.is_dir():
        raise NotADirectoryError(20, f"{q} is a file, not a folder")
    for m in reversed(missing):
        m.mkdir()
        created.append(m)


def check_folder(name: str, flag: str, path, keep: bool = False) -> Path:
    """A folder granjax will write into (``--out DIR``, ``--resume DIR``): a folder already, or
    creatable; a file can be written in it (probed with a temporary file, removed). Folders it
    had to create are removed again unless ``keep``. ``CLIError`` (one line naming ``flag``)
    otherwise."""
    p = Path(path)
    tag = f"{name} = {str(path)!r}"
    if os.path.lexists(p) and not p.is_dir():
        raise CLIError(f"{tag} is a file, not a folder ({flag} DIR takes a folder)")
    created: list = []
    try:
        _make_folders(p, created)
        fd, probe = tempfile.mkstemp(dir=p, prefix=".granjax-probe-")
        os.close(fd)
        os.unlink(probe)
    except NotADirectoryError as e:
        raise CLIError(f"{tag} cannot be a folder: {e.strerror} ({flag} DIR)") from None
    except OSError as e:
        what = "cannot be created" if created or not p.exists() else "is not writable"
        raise CLIError(f"{tag} {what} ({_problem(e)}) ({flag} DIR)") from None
    finally:
        if not keep:
            for m in reversed(created):
                with contextlib.suppress(OSError):
                    m.rmdir()
    return p


def check_file(name: str, flag: str, path) -> Path:
    """A file granjax will write (``plot --output PNG``): not a folder; its folder exists or is
    created; it can be opened for writing (an existing file is not changed). ``CLIError``
    (one line naming ``flag``) otherwise."""
    p = Path(path)
    tag = f"{name} = {str(path)!r}"
    if p.is_dir():
        raise CLIError(f"{tag} is a folder, not a file ({flag} takes a file name)")
    try:
        _make_folders(p.parent, [])
        if p.exists():
            with open(p, "ab"):
                pass
        else:
            with open(p, "xb"):
                pass
            p.unlink()
    except NotADirectoryError as e:
        raise CLIError(f"{tag} cannot be written: {e.strerror} ({flag})") from None
    except OSError as e:
        raise CLIError(f"{tag} cannot be written ({_problem(e)}) ({flag})") from None
    return p


def check_resume(path) -> None:
    """``--resume DIR``: a writable folder (or one that can be created: the first checkpoint
    creates it) whose ``batch.npz``, when there, is a file (its contents are checked when it
    is read, before anything runs)."""
    if path is None:
        return
    p = check_folder("resume", "--resume", path)
    ck = p / drivers.CHECKPOINT_FILE
    if ck.is_dir():
        raise CLIError(f"resume = {str(path)!r} holds a folder {drivers.CHECKPOINT_FILE} where "
                       f"the checkpoint file goes; choose another --resume folder (--resume DIR)")
    if ck.exists():
        checkpoint.check_file(ck)  # a corrupted one is refused before anything is compiled


def keep_results(obj) -> Path | None:
    """Write ``obj`` as JSON to ``granjax-results-<time>.json`` in the current folder, else in
    the temporary folder; the path, or ``None`` when neither can be written."""
    name = f"granjax-results-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.json"
    text = json.dumps(jsonable(obj), allow_nan=False) + "\n"
    for folder in (Path.cwd(), Path(tempfile.gettempdir())):
        path = folder / name
        try:
            with open(path, "x") as f:
                f.write(text)
            return path
        except OSError:
            with contextlib.suppress(OSError):
                path.unlink()
    return None


def _silence_stdout(out) -> None:
    """After a failed write to stdout: point its descriptor at /dev/null so that the flush at
    exit does not fail a second time."""
    with contextlib.suppress(Exception):
        if out is sys.stdout or out is sys.__stdout__:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, out.fileno())


def emit(obj, out, as_json: bool, table=None) -> None:
    """Write the results ``obj`` (a JSON-able dict) to ``out``: one JSON object, or
    ``table(jsonable(obj), out)``; flushed. When that fails (a full disk, /dev/full, a closed
    stream, but not a broken pipe) the results are kept in a fallback file and ``OutputError``
    says where."""
    try:
        if as_json or table is None:
            _dump(obj, out)
        else:
            table(jsonable(obj), out)
            out.flush()
    except BrokenPipeError:
        raise
    except (OSError, ValueError) as e:  # ValueError: I/O on a closed file
        _silence_stdout(out)
        where = getattr(out, "name", "the output")
        kept = keep_results(obj)
        why = _problem(e) if isinstance(e, OSError) else str(e)
        if kept is None:
            raise OutputError(f"could not write the results to {where} ({why}), nor keep them "
                              f"in a file in {Path.cwd()} or {tempfile.gettempdir()}") from None
        raise OutputError(f"could not write the results to {where} ({why}); they are kept in "
                          f"{kept}") from None


def _provenance() -> dict:
    """What makes a results file traceable: package versions and git revision (the same
    entries as a checkpoint's and as ``granjax reproduce``'s meta.json)."""
    return dict(provenance())


def _dump(obj, out) -> None:
    out.write(json.dumps(jsonable(obj), allow_nan=False) + "\n")
    out.flush()


def _f(x, width=11, prec=5) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return f"{'n/a':>{width}}"
    return f"{x:>{width}.{prec}g}"


def _pm(x, err) -> str:
    return f"{_f(x)} +- {_f(err, 9, 3).strip() if err is not None else 'n/a'}"


def _header(j: dict, sweep: bool) -> list[str]:
    phi = "" if sweep else f"phi = {j['phi']:g} deg, "
    return [
        f"pile: N = {j['N']}, {phi}phi_s = {j['phi_s']:g} deg, rho = {j['rho']:g}, J = {j['J']:g}",
        f"run:  start {j['start']}, seed {j['seed']}, method {j['method']}, model {j['model']}, "
        f"dt = {j['dt']:g}, t_transient = {j['t_transient']:g}, t_average = {j['t_average']:g}, "
        f"replicas {j['replicas']}, batches {j['batches']}, v_catch = {j['v_catch']:g}, "
        f"theta_catch = {j['theta_catch']:g}, "
        f"omega0 = {j['omega0']:g}",
    ]


def _shown_layers(N: int, max_rows: int = 24, top: int = 5) -> list[int]:
    """Layers (1-based) of the printed profile: all for small N, else every k-th plus the top."""
    if N <= max_rows + top:
        return list(range(1, N + 1))
    k = math.ceil(N / max_rows)
    return sorted(set(range(1, N + 1, k)) | set(range(N - top + 1, N + 1)))


def _table_simulate(j: dict, out) -> None:
    lines = _header(j, sweep=False)
    lines.append(f"errors: {j['error_source']}")
    lines.append("")
    lines.append(f"{'measure':<9}{'value':>11}    {'error':<9}")
    for k in ("Q", "E", "H_b", "Gamma_b", "H_s", "Gamma_s"):
        lines.append(f"{k:<9}{_pm(j[k], j.get(k + '_err'))}")
    lines.append("")
    lines.append(f"energy:  start {_f(j['energy_start'], 0)}, end {_f(j['energy_end'], 0)}, "
                 f"dissipated {_f(j['dissipated'], 0)}, largest rise over a check "
                 f"{_f(j['max_energy_rise'], 0)}")
    lines.append(f"steps:   {j['steps']} grid steps, {j['sub_steps']} sub-steps, "
                 f"{j['crossings']} crossings, {j['catches']} catches, {j['slips']} slips")
    lines.append(f"time:    {j['wall_s']:.3g} s integrating, {j['compile_s']:.3g} s compiling")
    lines.append("")
    N = j["N"]
    rows = _shown_layers(N)
    note = "" if len(rows) == N else (
        f"; {len(rows)} of {N} layers shown: a stride of {rows[1] - rows[0]}, then the top ones")
    lines.append(f"profile v_n (layer 1 on the fixed bottom, layer {N} the free surface{note})")
    lines.append(f"{'layer':>5}{'v_n':>12}{'error':>12}{'hops':>8}")
    v, e, h = j["v_mean"], j["v_mean_err"], j["hops"]
    for n in rows:
        lines.append(f"{n:>5} {_f(v[n - 1])} {_f(e[n - 1])}{h[n - 1]:>8}")
    out.write("\n".join(lines) + "\n")


def _table_sweep(obj: dict, out) -> None:
    res = obj["results"]
    lines = _header(res[0], sweep=True)
    lines.append(f"errors: {res[0]['error_source']}")
    lines.append(f"time:   {obj['wall_s']:.3g} s integrating, {obj['compile_s']:.3g} s compiling "
                 f"({len(res)} angles in one batch)")
    lines.append("")
    lines.append(f"{'phi':>8} {'H_b':>11} {'+- err':>9} {'Gamma_b':>11} {'H_s':>11} "
                 f"{'Gamma_s':>11} {'v_top':>11}")
    for r in res:
        v_top = r["v_mean"][-1] if r["v_mean"] else None
        lines.append(f"{r['phi']:>8.4g} {_f(r['H_b'])} {_f(r['H_b_err'], 9, 3)} {_f(r['Gamma_b'])} "
                     f"{_f(r['H_s'])} {_f(r['Gamma_s'])} {_f(v_top)}")
    out.write("\n".join(lines) + "\n")


@contextlib.contextmanager
def _precision(float32: bool):
    """float64 (``enable_x64()``) unless float32 is asked for; the previous setting is put back
    afterwards (for in-process callers)."""
    prev = bool(jax.config.read("jax_enable_x64"))
    if float32:
        jax.config.update("jax_enable_x64", False)
    else:
        enable_x64()
    try:
        with warnings.catch_warnings():
            if float32:  # asked for explicitly: the library's reminder is noise here
                warnings.filterwarnings("ignore", message=r"granjax is running in float32")
            yield
    finally:
        jax.config.update("jax_enable_x64", prev)


@contextlib.contextmanager
def _one_line_warnings(err):
    """Warnings as one line each on stderr: ``granjax: warning: <message>``."""
    old = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        msg = " ".join(str(message).split())
        err.write(f"{PROG}: warning: {msg}\n")

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = old


# ------------------------------------------------------------------------ commands

def _cmd_simulate(args, out) -> None:

    sharding.request_devices("auto")  # before JAX starts: one CPU device per core (replicas)
    params, run = _build(args)
    if args.model == "full" and args.method != "stickslip":
        raise CLIError(f"method = {args.method!r}: the full model has one integrator "
                       "(--method stickslip) (--method)")
    check_resume(args.resume)
    with _precision(args.float32):
        if args.model == "full":
            resources.check_fits(params, full.full_run(run), run.replicas)
            res = full.simulate_full(params, run, progress=args.progress,
                                     checkpoint=args.resume)
        else:  # simulate checks the memory itself (drivers.check_inputs), before compiling
            res = drivers.simulate(params, run, progress=args.progress, checkpoint=args.resume)
    emit(res.to_json() | _provenance(), out, args.json, _table_simulate)


def _cmd_sweep(args, out) -> None:

    phis = phi_grid(*args.phi_range)
    if args.model == "full":
        raise CLIError("model = 'full' runs with `granjax simulate --model full` (or "
                       "granjax.full.sweep_full in Python); sweep takes trap or averaged (--model)")
    params, run = _build(args, phi=float(phis[0]))
    try:  # before JAX starts: --devices N may ask XLA_FLAGS for N host devices
        sharding.request_devices(args.devices)
        used = len(sharding.device_list(args.devices, len(phis) * args.replicas) or [None])
    except ValueError as e:
        raise CLIError(f"{' '.join(str(e).split())} (--devices)") from None
    check_resume(args.resume)
    with _precision(args.float32):
        # sweep checks the memory itself (drivers.check_inputs), before compiling
        results, wall, comp = drivers.sweep(params, phis, run, progress=args.progress,
                                            devices=args.devices, checkpoint=args.resume)
    if not sharding.is_main_process():  # several hosts: process 0 reports
        return
    res = [r.to_json() for r in results]
    common = {k: v for k, v in res[0].items()
              if k in ("N", "phi_s", "rho", "J") or k in results[0].run}
    obj = {"results": res, "phis": [r["phi"] for r in res], "wall_s": wall, "compile_s": comp,
           "devices_used": used, **common, **_provenance()}
    emit(obj, out, args.json, _table_sweep)


def _cmd_reproduce(args, out) -> None:

    figs = R.parse_only(args.only)
    RunSpec(dt=args.dt, seed=args.seed)  # validation (exit 2 naming --dt / --seed)
    if not args.out and not args.estimate:
        raise CLIError("out = (none): an output directory is required (--out DIR)")
    cmd = "granjax reproduce" + (" --quick" if args.quick else "") + \
        (f" --only {','.join(figs)}" if args.only else "") + \
        (f" --dt {args.dt:g}" if args.dt != 0.01 else "") + \
        (f" --seed {args.seed}" if args.seed else "") + f" --out {args.out}"
    if args.refit:
        if not Path(args.out).is_dir():
            raise CLIError(f"out = {args.out!r} is not a directory of reproduced figures (--out DIR)")
        check_folder("out", "--out", args.out)
        pngs = [str(p) for p in R.refit(args.out)]
        emit({"refitted": pngs}, out, False, lambda o, f: f.write("".join(f"{p}\n" for p in pngs)))
        return
    if args.estimate:
        cfg = R.config(args.quick, dt=args.dt, seed=args.seed)
        rows = R.estimate(cfg, figs)
        total = sum(r["estimate_s"] for r in rows) + R.COMPILE_S * len(rows)

        def table(obj, f):
            for r in rows:
                f.write(f"{r['stage']:<14} {r['pile_time_units']:>12.0f} pile time units  "
                        f"~{r['estimate_s']:>9.0f} s   {r['description']}\n")
            f.write(f"total ~{total:.0f} s ({total / 3600:.2f} h) in {cfg['mode']} mode, "
                    f"from the cost table in granjax.reproduce (2-core box)\n")
        emit({"mode": cfg["mode"], "stages": rows, "estimate_s": total}, out, args.json, table)
        return
    check_folder("out", "--out", args.out)
    sharding.request_devices("auto")  # before JAX starts: the stages' batches use every core
    with _precision(False):
        summary = R.run(args.out, quick=args.quick, only=figs, dt=args.dt, seed=args.seed,
                        progress=args.progress, resume=args.resume, cmd=cmd)

    def table(obj, out):
        out.write(f"wrote {len(obj['figures'])} figures under {args.out} in "
                  f"{obj['wall_s']:.1f} s; comparison: {Path(args.out) / 'comparison.md'}\n")
    emit(summary, out, args.json, table)


_RAMP_FLAGS = {"phi_from": "--from", "phi_to": "--to", "rate": "--rate", "window": "--window",
               "t_prepare": "--t-prepare", "replica": "--replica"}


def _cmd_ramp(args, out) -> None:
    if args.replica < 0:
        raise CLIError(f"replica = {args.replica} must be an integer >= 0 (--replica)")
    try:
        params = Params.from_degrees(N=args.N, phi=args.phi_from, phi_s=args.phi_s, rho=args.rho,
                                     J=args.J)
        run = RunSpec(dt=args.dt, start=args.start, seed=args.seed, method=args.method,
                      model=args.model, omega0=args.omega0, v_catch=args.v_catch,
                      theta_catch=args.theta_catch)
        ramp.check_ramp(params, run, phi_from_deg=args.phi_from, phi_to_deg=args.phi_to,
                        rate=args.rate, window=args.window, t_prepare=args.t_prepare)
    except ValueError as e:
        msg = " ".join(str(e).split())
        flag = _RAMP_FLAGS.get(msg.split(" ", 1)[0])
        raise CLIError(f"{msg} ({flag})" if flag else _with_flag(msg)) from None
    ck = None
    if args.resume is not None:
        d = check_folder("resume", "--resume", args.resume)
        ck = d / ramp.CHECKPOINT_FILE
        if ck.is_dir():
            raise CLIError(f"resume = {str(args.resume)!r} holds a folder {ramp.CHECKPOINT_FILE} "
                           f"where the checkpoint file goes; choose another --resume folder "
                           f"(--resume DIR)")
        if ck.exists():
            checkpoint.check_file(ck)  # a corrupted one is refused before anything compiles
    show = args.progress if args.progress is not None else sys.stderr.isatty()
    with _precision(args.float32):
        resources.check_fits(params, run, 1)
        if ck is not None:
            ck.parent.mkdir(parents=True, exist_ok=True)
        res = ramp.ramp(params, run, phi_from_deg=args.phi_from, phi_to_deg=args.phi_to,
                        rate=args.rate, window=args.window, t_prepare=args.t_prepare,
                        replica=args.replica, checkpoint=ck, resume=ck is not None,
                        progress=show)
    read = ramp.read_windows(res)
    obj = dict(read, N=args.N, phi_s=args.phi_s, rho=args.rho, J=args.J, phi_from=args.phi_from,
               phi_to=args.phi_to, rate=float(res["rate"]), window=float(res["window"]),
               t_prepare=float(res["t_prepare"]), seed=args.seed, replica=args.replica,
               start=args.start, dt=args.dt, method=args.method, model=args.model,
               omega0=args.omega0, v_catch=args.v_catch, theta_catch=args.theta_catch,
               min_hops=ramp.MIN_HOPS, flow_layers=ramp.FLOW_LAYERS,
               windows_n=len(read["windows"]), wall_s=float(res["wall_s"]),
               units=dict(phi="deg", rate="rad per time unit", time="(d/g)^1/2",
                          velocity="(g d)^1/2", depth="d"),
               dtype="float32" if args.float32 else "float64")
    emit(obj | _provenance(), out, args.json, _table_ramp)


def _bound(v, below, above) -> str:
    if v is not None:
        return f"{v:.4g} deg"
    if below is not None:
        return f"not reached (below {below:.4g} deg, the ramp's lowest window)"
    if above is not None:
        return f"none (above {above:.4g} deg, the ramp's highest window)"
    return "n/a"


def _table_ramp(j: dict, out) -> None:
    lines = [f"pile: N = {j['N']}, phi_s = {j['phi_s']:g} deg, rho = {j['rho']:g}, J = {j['J']:g}",
             f"ramp: {j['phi_from']:g} -> {j['phi_to']:g} deg at {j['rate']:+g} rad per time unit, "
             f"windows of {j['window']:g}, prepared {j['t_prepare']:g} ({j['start']} start, seed "
             f"{j['seed']}, replica {j['replica']}), method {j['method']}, dt = {j['dt']:g}",
             "", f"{'phi':>8} {'H_b':>9} {'H_s':>9} {'Gamma_s':>9} {'v_N':>9} {'hopping':>8}  state"]
    for w in j["windows"]:
        vN = w["v_mean"][-1] if w.get("v_mean") else None
        lines.append(f"{w['phi']:>8.4g} {_f(w.get('H_b'), 9, 4)} {_f(w.get('H_s'), 9, 4)} "
                     f"{_f(w.get('Gamma_s'), 9, 4)} {_f(vN, 9, 4)} {w['hopping_layers']:>8}  "
                     f"{w['state']}")
    lines += ["", f"phi_d (>= {j['flow_layers']} layers hop): "
                  f"{_bound(j['phi_d'], j['phi_d_below'], j['phi_d_above'])}"
              + (f" ({j['phi_d_note']})" if j.get("phi_d_note") else ""),
              f"phi_stop (any layer hops): "
              f"{_bound(j['phi_stop'], j['phi_stop_below'], j['phi_stop_above'])}",
              "states along the ramp: " + "; ".join(
                  f"{s['state']} {s['phi_first']:.4g}..{s['phi_last']:.4g} deg ({s['windows']})"
                  for s in j["states"]["segments"]),
              f"time: {j['wall_s']:.3g} s"]
    out.write("\n".join(lines) + "\n")


def _cmd_plot(args, out) -> None:

    if args.output and len(args.paths) > 1:
        raise CLIError("output = one PNG path, but several figures were given (--output)")
    for p in args.paths:
        if not Path(p).exists():
            raise CLIError(f"DIR/FIG = {p!r} does not exist (a figure folder written by "
                           f"granjax reproduce)")
    if args.output:
        check_file("output", "--output", args.output)
    for p in args.paths:
        png = str(R.redraw(p, args.output))
        emit({"png": png}, out, False, lambda o, f: f.write(f"{o['png']}\n"))


_GRAD_FLAGS = {"observable": "--observable", "wrt": "--wrt", "method": "--method",
               "mode": "--mode", "N": "--N"}


def _cmd_grad(args, out) -> None:
    def flagged(e):
        msg = " ".join(str(e).split())
        name = msg.split(" ", 1)[0]
        flag = _GRAD_FLAGS.get(name) or _FLAGS.get(name)
        return CLIError(f"{msg} ({flag})" if flag else msg)

    try:
        params = Params.from_degrees(N=args.N, phi=args.phi, phi_s=args.phi_s, rho=args.rho,
                                     J=args.J)
        run = RunSpec(dt=args.dt, t_transient=args.t_transient, t_average=args.t_average,
                      seed=args.seed, replicas=args.replicas, batches=args.batches,
                      omega0=args.omega0, v_catch=args.v_catch, theta_catch=args.theta_catch,
                      method=args.integrator, start=args.start)
        with _precision(False):
            n_wrt = len(args.wrt.split(",")) if isinstance(args.wrt, str) else 4
            resources.check_fits(params, run, run.replicas * (1 + n_wrt))
            res = G.gradient(params, run, args.observable, args.wrt, method=args.method,
                             mode=args.mode)
    except NotImplementedError as e:  # method 'fd'/'windowed' without granjax.sensitivity.shadowing
        raise CLIError(f"method = {args.method!r}: {' '.join(str(e).split())} (--method)") from None
    except ValueError as e:
        raise flagged(e) from None
    echo = dict(N=args.N, phi=args.phi, phi_s=args.phi_s, rho=args.rho, J=args.J, dt=args.dt,
                t_transient=run.n_steps(run.t_transient) * run.dt,
                t_average=run.n_steps(run.t_average) * run.dt, seed=args.seed,
                replicas=args.replicas, integrator=args.integrator)
    res["units"] = dict(res["units"], angles_in="degrees (the derivatives are per radian)")
    obj = {k: res[k] for k in ("value", "grad", "grad_err", "units")}
    obj.update({k: v for k, v in res.items() if k not in obj})
    obj.update(echo)
    if args.json:
        emit(obj | _provenance(), out, True)
        return
    lines = [f"pile: N = {args.N}, phi = {args.phi:g} deg, phi_s = {args.phi_s:g} deg, "
             f"rho = {args.rho:g}, J = {args.J:g}",
             f"gradient: method {res['method']}" + (f", mode {res['mode']}" if res["mode"] else "")
             + f", errors from {res.get('error_source', 'n/a')}",
             f"{args.observable} = {_f(res['value'], 0, 10).strip()}  [{res['units']['value']}]",
             ""]
    for w in res["wrt"]:
        err = res["grad_err"][w]
        lines.append(f"d {args.observable} / d {w:<6} = {_f(res['grad'][w], 14, 8)} +- "
                     f"{_f(err, 9, 3).strip() if err is not None else 'n/a'}  "
                     f"[{res['units'][w]}]")
    if res.get("warning"):
        lines += ["", f"warning: {res['warning']}"]
    emit(obj | _provenance(), out, False, lambda _, o: o.write("\n".join(lines) + "\n"))


# ------------------------------------------------------------------------ entry point

def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI with ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    parser = build_parser()
    try:
        args, extra = parser.parse_known_args(argv)
        if extra:  # reported by the command's parser: its flags give the "did you mean" hint
            parser.commands[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
    except SystemExit as e:  # --help, --version, argparse errors (already printed)
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)

    out, err = sys.stdout, sys.stderr
    try:
        with _one_line_warnings(err):
            setup_cache(args)  # the persistent compilation cache, unless --no-cache
            args.handler(args, out)
    except CLIError as e:
        err.write(f"{PROG}: error: {' '.join(str(e).split())}\n")
        return EXIT_USAGE
    except ValueError as e:  # validation of Params / RunSpec / sweep, stability limit, memory
        err.write(f"{PROG}: error: {_with_flag(e, args.command)}\n")
        return EXIT_USAGE
    except SimulationError as e:
        err.write(f"{_bar_newline(args, err)}{PROG}: simulation failed: "
                  f"{' '.join(str(e).split())}\n")
        return EXIT_FAILED
    except KeyboardInterrupt:
        err.write(f"\n{PROG}: interrupted{resume_hint(args)}\n")
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # e.g. `granjax ... | head`: quiet, like other Unix tools
        with contextlib.suppress(Exception):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        return EXIT_FAILED
    except OutputError as e:
        err.write(f"{_bar_newline(args, err)}{PROG}: error: {' '.join(str(e).split())}\n")
        return EXIT_WRITE
    except OSError as e:  # a file granjax writes during a run (a full disk, a removed folder)
        where = f": {e.filename}" if e.filename else ""
        err.write(f"{_bar_newline(args, err)}{PROG}: error: could not write or read a file"
                  f"{where} ({_problem(e)})\n")
        return EXIT_WRITE
    return EXIT_OK


def _bar_newline(args, err) -> str:
    """A newline when a progress bar may have been left open on stderr."""
    progress = getattr(args, "progress", None)
    return "\n" if (progress or (progress is None and err.isatty())) else ""


def resume_hint(args) -> str:
    """What the interrupt message adds: how to continue (``--resume DIR`` given, or the
    checkpoints of ``reproduce --out DIR``) or how to make the run resumable."""
    cmd = getattr(args, "command", None)
    if cmd in ("simulate", "sweep", "ramp"):
        if args.resume:
            return f"; rerun the same command with --resume {args.resume} to continue"
        return "; add --resume DIR to make a run resumable"
    if cmd == "reproduce" and args.out and not (args.estimate or args.refit):
        state = Path(args.out) / ".state"
        if args.resume:
            return f"; rerun the same command (with --resume) to continue from {state}"
        return f"; rerun the same command with --resume to continue from {state}"
    return ""


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
