"""The policy: network inputs (features), the Flax networks of both variants, the model
as pure functions of its parameters, rollout policies, and its compute cost.

Imports the environment, never the training code (env <- policy <- train).
"""

from typing import TYPE_CHECKING

from jaxvrp._lazy import attach

if TYPE_CHECKING:  # the public names, each imported on first use (jaxvrp._lazy)
    from jaxvrp.policy.config import ModelConfig
    from jaxvrp.policy.model import (
        ModelPolicy,
        PolicyModel,
        make_greedy_policy,
        make_policy,
        make_sampling_policy,
    )

__getattr__, __dir__ = attach(__name__, __file__)

__all__ = [
    "ModelConfig",
    "ModelPolicy",
    "PolicyModel",
    "make_greedy_policy",
    "make_policy",
    "make_sampling_policy",
]
