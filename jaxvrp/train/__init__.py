"""Training: pure losses, the stages (FO expert, MACOPO, MAPG) on the shared rollout,
runs with checkpoints and resumption, and `load_policy`.

Imports the environment and the policy (env <- policy <- train).
"""

from typing import TYPE_CHECKING

from jaxvrp._lazy import attach

if TYPE_CHECKING:  # the public names, each imported on first use (jaxvrp._lazy)
    from jaxvrp.train.checkpoint import LoadedRun, load_policy, load_run
    from jaxvrp.train.config import TrainConfig
    from jaxvrp.train.run import Trainer, make_train, make_train_fn, read_metrics
    from jaxvrp.train.stages import Stage, TrainState

__getattr__, __dir__ = attach(__name__, __file__)

__all__ = [
    "LoadedRun",
    "Stage",
    "TrainConfig",
    "TrainState",
    "Trainer",
    "load_policy",
    "load_run",
    "make_train",
    "make_train_fn",
    "read_metrics",
]
