"""The masks a policy's logits carry, built in one place: the action mask of an
observation with the depot guard, and the node-order mask of the observed customers.

The depot guard (`ModelConfig.depot_guard`, on by default): a vehicle at the depot may
not pick the depot while one of the customers it observes can still be reached before its
due time at the mean speed V. In a static instance "depot while at the depot" ends the
vehicle's day (rule 3 of the dynamics, on the environment page of the docs); without the
guard a PO policy retired up to 73% of its fleet at t = 0 with work in sight at
N = 1,000 (benchmarks/scale_retirement.py).
It reads the observation only (the depot's distance, each slot's distance and due time
relative to now), so it keeps a PO policy's decisions within what the vehicle sees.
The environment's rule 3 and the heuristics are unchanged: the guard is the policy's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxvrp.env.types import Observation

# Observation.customer_features columns the guard reads (jaxvrp.env.types)
DIST, DUE_REL = 2, 4


def idle_refused(obs: Observation, mean_speed: float) -> jax.Array:
    """[] bool: the acting vehicle is at the depot (its distance to the depot is 0) and
    an observed customer can be reached before its due time at `mean_speed`
    (t + dist / V <= due)."""
    f = obs.customer_features
    reachable = obs.customer_mask & (f[:, DUE_REL] - f[:, DIST] / mean_speed >= 0)
    return (obs.depot_features[2] == 0) & jnp.any(reachable)


def action_mask(obs: Observation, mean_speed: float, depot_guard: bool) -> jax.Array:
    """[1+K2] bool, True = allowed: the observation's action mask (slot 0 the depot, then
    the filled customer slots), with the depot refused by the guard (`idle_refused`)
    when `depot_guard`."""
    if not depot_guard:
        return obs.action_mask
    mask = obs.action_mask
    return mask.at[0].set(mask[0] & ~idle_refused(obs, mean_speed))


def node_mask(obs: Observation, num_customers: int) -> jax.Array:
    """[N] bool: customer node j (row j-1) is in one of the observation's filled slots; a
    scatter of the K2 slots (O(K2 + N), not a [K2, N] comparison)."""
    rows = jnp.where(obs.customer_mask, obs.customer_nodes - 1, num_customers)  # N: dropped
    return jnp.zeros((num_customers,), bool).at[rows].set(True, mode="drop")
