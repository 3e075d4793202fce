"""Training: pure losses, the stages (FO expert, MACOPO, MAPG) on the shared rollout,
runs with checkpoints and resumption, and `load_policy`.

Imports the environment and the policy (env <- policy <- train).
"""

from jaxvrp.train.checkpoint import LoadedRun, load_policy, load_run
from jaxvrp.train.config import TrainConfig
from jaxvrp.train.run import Trainer, make_train, read_metrics
from jaxvrp.train.stages import Stage, TrainState

__all__ = [
    "LoadedRun",
    "Stage",
    "TrainConfig",
    "TrainState",
    "Trainer",
    "load_policy",
    "load_run",
    "make_train",
    "read_metrics",
]
