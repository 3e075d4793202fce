"""jaxvrp: multi-vehicle routing with time windows under restricted observability, in JAX."""

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.constants import (
    ABSENT,
    DEPOT,
    EXPIRED,
    HIDDEN,
    LATE,
    PENDING,
    SERVED,
    STATUS_NAMES,
)
from jaxvrp.env.dynamics import VRPTW
from jaxvrp.env.files import read_instance
from jaxvrp.env.heuristics import (
    heuristic_policies,
    make_earliest_due_feasible,
    make_nearest_feasible,
    random_policy,
)
from jaxvrp.env.padding import pad_instance
from jaxvrp.env.rollout import Policy, Trajectory, batch_reset, rollout
from jaxvrp.env.types import Instance, Observation, State, TimeStep
from jaxvrp.env.validation import validate_instance
from jaxvrp.eval import k_sweep
from jaxvrp.policy.config import ModelConfig
from jaxvrp.policy.model import (
    ModelPolicy,
    PolicyModel,
    make_greedy_policy,
    make_policy,
    make_sampling_policy,
)
from jaxvrp.train import TrainConfig, load_policy, make_train

__version__ = "0.1.0"

__all__ = [
    "ABSENT",
    "DEPOT",
    "EXPIRED",
    "HIDDEN",
    "LATE",
    "PENDING",
    "SERVED",
    "STATUS_NAMES",
    "VRPTW",
    "EnvConfig",
    "Instance",
    "ModelConfig",
    "ModelPolicy",
    "Observation",
    "Policy",
    "PolicyModel",
    "State",
    "TimeStep",
    "TrainConfig",
    "Trajectory",
    "batch_reset",
    "heuristic_policies",
    "k_sweep",
    "load_policy",
    "make_earliest_due_feasible",
    "make_greedy_policy",
    "make_nearest_feasible",
    "make_policy",
    "make_sampling_policy",
    "make_train",
    "pad_instance",
    "random_policy",
    "read_instance",
    "rollout",
    "validate_instance",
]
