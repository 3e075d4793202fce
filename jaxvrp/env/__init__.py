"""The environment: instances, the discrete-event dynamics, the k-nearest observation, the
shared rollout, hand-written policies, the NumPy reference and the viewer.

Nothing here imports the policy or training code (the import direction is env <- policy
<- train).
"""

from typing import TYPE_CHECKING

from jaxvrp._lazy import attach

if TYPE_CHECKING:  # the public names, each imported on first use (jaxvrp._lazy)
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
    from jaxvrp.env.heuristics import (
        heuristic_policies,
        make_earliest_due_feasible,
        make_nearest_feasible,
        random_policy,
    )
    from jaxvrp.env.instance_files import read_instance
    from jaxvrp.env.padding import pad_instance
    from jaxvrp.env.resample import resample_unknown
    from jaxvrp.env.rollout import Policy, Trajectory, batch_reset, rollout
    from jaxvrp.env.types import Instance, Observation, State, TimeStep
    from jaxvrp.env.validation import validate_instance

__getattr__, __dir__ = attach(__name__, __file__)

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
    "Observation",
    "Policy",
    "State",
    "TimeStep",
    "Trajectory",
    "batch_reset",
    "heuristic_policies",
    "make_earliest_due_feasible",
    "make_nearest_feasible",
    "pad_instance",
    "random_policy",
    "read_instance",
    "resample_unknown",
    "rollout",
    "validate_instance",
]
