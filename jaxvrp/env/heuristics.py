"""Hand-written policies that run through `rollout` like learned ones.

Each is `policy(key, state, timestep, carry) -> (node, info, carry)` and reads only
`timestep.observation` (so it respects the vehicle's partial observability).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.types import Observation, State, TimeStep

# Column indices in Observation.customer_features.
_DIST, _DUE_REL = 2, 4


def slot_to_node(observation: Observation, slot: jax.Array) -> jax.Array:
    """[] int32: the node behind action slot `slot` (0 = depot, i = customer slot i-1)."""
    nodes = jnp.concatenate([jnp.zeros((1,), jnp.int32), observation.customer_nodes])
    return nodes[slot]


def random_policy(key: jax.Array, state: State, timestep: TimeStep, carry: Any = None):
    """Uniform among the valid action slots (depot included). Consumes `key`.

    Draws u ~ U[0, #valid) and takes the slot whose running count of valid slots
    passes u: one uniform and a cumsum, cheaper than `jax.random.categorical`.
    """
    del state
    mask = timestep.observation.action_mask
    count = jnp.sum(mask)
    u = jnp.floor(jax.random.uniform(key) * count).astype(jnp.int32)
    slot = jnp.argmax((jnp.cumsum(mask) > u) & mask)
    return slot_to_node(timestep.observation, slot), {}, carry


def feasible_slots(observation: Observation, mean_speed: float) -> jax.Array:
    """[K2] bool: observed customers reachable by their due time at the mean speed."""
    feats = observation.customer_features
    return observation.customer_mask & (feats[:, _DIST] / mean_speed <= feats[:, _DUE_REL])


def make_nearest_feasible(config: EnvConfig):
    """The nearest observed customer reachable before its due time at the mean speed,
    else the depot. Deterministic."""

    def policy(key, state, timestep, carry=None):
        del key, state
        obs = timestep.observation
        ok = feasible_slots(obs, config.mean_speed)
        slot = jnp.where(jnp.any(ok), jnp.argmax(ok) + 1, 0)  # slots are nearest first
        return slot_to_node(obs, slot), {}, carry

    return policy


def make_earliest_due_feasible(config: EnvConfig):
    """Among the feasible observed customers, the one with the earliest due time (ties:
    the nearer), else the depot. Deterministic."""

    def policy(key, state, timestep, carry=None):
        del key, state
        obs = timestep.observation
        ok = feasible_slots(obs, config.mean_speed)
        due = jnp.where(ok, obs.customer_features[:, _DUE_REL], jnp.inf)
        slot = jnp.where(jnp.any(ok), jnp.argmin(due) + 1, 0)
        return slot_to_node(obs, slot), {}, carry

    return policy


def heuristic_policies(config: EnvConfig) -> dict[str, Any]:
    """The three baselines by name."""
    return {
        "random": random_policy,
        "nearest_feasible": make_nearest_feasible(config),
        "earliest_due_feasible": make_earliest_due_feasible(config),
    }
