"""Evaluation: the k-sweep (every view of a grid of k1 and k2, on fixed instance sets)
against the baselines and the hindsight reference, and its reports (JSON, CSV, tables,
plots).

Modules, in the order a sweep uses them: `config` (`SweepConfig`, every setting),
`protocol` (`k_sweep`, `file_sweep`: sets of sizes or files), `grid` (the views and the
fixed instance sets), `runs` (trained runs built for a set's size), `sweep` (one set:
`sweep_instances`), `evaluator` (one method's compiled episodes), `tv` (the TV distance
to the expert), `results` (rows and ratios), `report` (files and plots), `stats`,
`hindsight` (the PyVRP reference) and `rolling` (the rolling-horizon baseline).

Imports the environment, the policy and the training runs (env <- policy <- train <- eval).
The hindsight reference and the rolling-horizon baseline need PyVRP
(`pip install 'jaxvrp[hindsight]'`), imported only when used.
"""

from typing import TYPE_CHECKING

from jaxvrp._lazy import attach

if TYPE_CHECKING:  # the public names, each imported on first use (jaxvrp._lazy)
    from jaxvrp.eval.config import SweepConfig
    from jaxvrp.eval.evaluator import decoding_label, make_evaluator
    from jaxvrp.eval.grid import View, fixed_instances, k_grid
    from jaxvrp.eval.lookahead import LookaheadPolicy, lookahead_label, make_lookahead_policy
    from jaxvrp.eval.protocol import file_sweep, k_sweep
    from jaxvrp.eval.report import markdown_table, plot_sweep, summary_table, write_sweep
    from jaxvrp.eval.results import EXPERT, HINDSIGHT, ROLLING, SweepResult
    from jaxvrp.eval.runs import LoadedPolicy, default_expert, load_for
    from jaxvrp.eval.stats import mean_ci
    from jaxvrp.eval.sweep import sweep_instances
    from jaxvrp.eval.tv import CompareWithExpert, node_probabilities, tv_distance

__getattr__, __dir__ = attach(__name__, __file__)

__all__ = [
    "EXPERT",
    "HINDSIGHT",
    "ROLLING",
    "CompareWithExpert",
    "LoadedPolicy",
    "LookaheadPolicy",
    "SweepConfig",
    "SweepResult",
    "View",
    "decoding_label",
    "default_expert",
    "file_sweep",
    "fixed_instances",
    "k_grid",
    "k_sweep",
    "load_for",
    "lookahead_label",
    "make_evaluator",
    "make_lookahead_policy",
    "markdown_table",
    "mean_ci",
    "node_probabilities",
    "plot_sweep",
    "summary_table",
    "sweep_instances",
    "tv_distance",
    "write_sweep",
]
