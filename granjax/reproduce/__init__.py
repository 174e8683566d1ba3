"""Reproduce the figures and stated numbers of Andreotti & Douady (PRE 63, 031305, 2001).

``granjax reproduce [--quick] [--only FIG,...] --out DIR`` runs the *stages* the chosen
figures need (each a set of steady runs or ramps), then writes, for every figure X,

    DIR/X/X.png       the picture (matplotlib; labelled axes with units, legends)
    DIR/X/data.npz    every array it was drawn from
    DIR/X/data.csv    the plotted points as a flat table
    DIR/X/meta.json   parameters, seeds, dt, durations, ramp rates, package versions, git
                      revision, wall times, and the figure's key numbers

and ``DIR/comparison.md`` (the paper's numbers beside ours) and ``DIR/summary.json``. Into a
folder that holds an earlier run's figures a run merges: its figures replace theirs, and
comparison.md and summary.json are rewritten from every figure folder present (an unreadable
one is reported there, not dropped).
``granjax plot DIR/X`` redraws a figure from its data alone (no simulation).

Every number comes from the accurate default integrator (``stickslip``) in float64. Steady
points run one pile at a time (``granjax.ramp.steady_point``; see that module for why not
vmapped), ramps through ``granjax.ramp.ramp`` (phi' in **rad** per time unit, as in the
paper's Sec. III C).

Modes: ``--quick`` (small N where the figure allows, short averages, coarse angle steps, fast
ramps: a smoke test of the whole pipeline, a few minutes on 2 cores; its numbers are not the
paper's statistics) and the full mode (the paper's statistics: >= 1000 time units per point
after a transient of 2000, replicas for error bars, ramps at the paper's 1e-5 rad per time
unit; hours: ``--estimate`` prints the plan and an estimate without running).

Angles in degrees at the edge, times in (d/g)^1/2, velocities in (g d)^1/2.

The package, by concept:

    config       FIGURES, TITLES, SETS, FIG_SETS, config / tiny_config, --only, --estimate
    stages       Reproduction: the simulations (memoised, checkpointed)
    figures      one builder per figure (BUILDERS): the data of each picture
    classify     moving layers, footnote [9]'s states, where the flow survives
    comparison   comparison.md (the paper's numbers beside ours; md_cell escapes a cell)
    pipeline     run (everything, end to end) and refit; a run into an earlier run's
                 folder merges (collect_figures, write_reports)
    granjax.figdata  data.npz / data.csv / meta.json and the PNG (shared with
                     granjax.full.compare); granjax.fits the guideline fit; granjax.plots the
                     drawers
"""

from ..figdata import load_figure, redraw, write_figure
from ..fits import fit_set
from .classify import STATES, classify_top, flowing, moving_block, n_moving, phi_d, ramp_stop
from .comparison import comparison, md_cell
from .config import (
                     COMPILE_S,
                     COST_S_PER_TU,
                     FIG_SETS,
                     FIGURES,
                     FULL_COST_S_PER_TU,
                     SETS,
                     TITLES,
                     config,
                     estimate,
                     parse_only,
                     stages_for,
                     tiny_config,
)
from .figures import BUILDERS, build
from .pipeline import collect_figures, refit, run, write_reports
from .stages import Reproduction

__all__ = ["FIGURES", "TITLES", "SETS", "FIG_SETS", "STATES", "COST_S_PER_TU",
           "FULL_COST_S_PER_TU", "COMPILE_S", "config", "tiny_config", "parse_only",
           "stages_for", "estimate", "Reproduction", "BUILDERS", "build", "write_figure",
           "load_figure", "redraw", "comparison", "run", "refit", "fit_set", "classify_top",
           "moving_block", "n_moving", "flowing", "phi_d", "ramp_stop", "collect_figures",
           "write_reports", "md_cell"]
