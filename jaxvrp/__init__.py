"""jaxvrp: multi-vehicle routing with time windows under restricted observability, in JAX."""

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
    from jaxvrp.eval import SweepConfig, k_sweep
    from jaxvrp.eval.lookahead import make_lookahead_policy
    from jaxvrp.policy.config import ModelConfig
    from jaxvrp.policy.model import (
        ModelPolicy,
        PolicyModel,
        make_greedy_policy,
        make_policy,
        make_sampling_policy,
    )
    from jaxvrp.shipped import example_file, shipped_instances, shipped_policies
    from jaxvrp.train import TrainConfig, load_policy, make_train, make_train_fn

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
    "ModelConfig",
    "ModelPolicy",
    "Observation",
    "Policy",
    "PolicyModel",
    "State",
    "SweepConfig",
    "TimeStep",
    "TrainConfig",
    "Trajectory",
    "batch_reset",
    "example_file",
    "heuristic_policies",
    "k_sweep",
    "load_policy",
    "make_earliest_due_feasible",
    "make_greedy_policy",
    "make_lookahead_policy",
    "make_nearest_feasible",
    "make_policy",
    "make_sampling_policy",
    "make_train",
    "make_train_fn",
    "pad_instance",
    "random_policy",
    "read_instance",
    "resample_unknown",
    "rollout",
    "shipped_instances",
    "shipped_policies",
    "validate_instance",
]


def _version() -> str:
    """The installed package's version (pyproject.toml is its one source); from a
    source tree on PYTHONPATH, pyproject.toml's own."""
    from importlib import metadata
    from pathlib import Path

    try:
        return metadata.version("jaxvrp")
    except metadata.PackageNotFoundError:
        import tomllib

        pyproject = Path(__file__).resolve().parent.parent / "pyproject.toml"
        try:
            return tomllib.loads(pyproject.read_text())["project"]["version"]
        except (OSError, KeyError, tomllib.TOMLDecodeError):
            return "unknown"


__version__ = _version()
