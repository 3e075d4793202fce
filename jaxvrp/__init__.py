"""jaxvrp: multi-vehicle routing with time windows under restricted observability, in JAX."""

from jaxvrp.config import EnvConfig
from jaxvrp.constants import DEPOT, EXPIRED, HIDDEN, LATE, PENDING, SERVED, STATUS_NAMES
from jaxvrp.env import VRPTW
from jaxvrp.heuristics import (
    heuristic_policies,
    make_earliest_due_feasible,
    make_nearest_feasible,
    random_policy,
)
from jaxvrp.rollout import Policy, Trajectory, batch_reset, rollout
from jaxvrp.types import Instance, Observation, State, TimeStep

__version__ = "0.1.0"

__all__ = [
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
    "Observation",
    "Policy",
    "State",
    "TimeStep",
    "Trajectory",
    "batch_reset",
    "heuristic_policies",
    "make_earliest_due_feasible",
    "make_nearest_feasible",
    "random_policy",
    "rollout",
]
