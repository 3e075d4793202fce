"""Evaluation: the k-sweep of SPEC section 6 against the baselines and the hindsight
reference, and its reports (JSON, CSV, tables, plots).

Imports the environment, the policy and the training runs (env <- policy <- train <- eval).
The hindsight reference needs PyVRP (`pip install 'jaxvrp[hindsight]'`), imported only
when used.
"""

from jaxvrp.eval.report import markdown_table, plot_sweep, write_sweep
from jaxvrp.eval.stats import mean_ci
from jaxvrp.eval.sweep import (
    CompareWithExpert,
    SweepResult,
    View,
    file_sweep,
    fixed_instances,
    k_grid,
    k_sweep,
    load_for,
    make_evaluator,
    node_probabilities,
    sweep_instances,
    tv_distance,
)

__all__ = [
    "CompareWithExpert",
    "SweepResult",
    "View",
    "file_sweep",
    "fixed_instances",
    "k_grid",
    "k_sweep",
    "load_for",
    "make_evaluator",
    "markdown_table",
    "mean_ci",
    "node_probabilities",
    "plot_sweep",
    "sweep_instances",
    "tv_distance",
    "write_sweep",
]
