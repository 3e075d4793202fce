"""The PO pass: a decision over the acting vehicle's own observed slots (K2 < N).

Each decision gathers the per-episode cache rows (`EpisodeCache.actor_rows`) of the
customers in its K2 slots and attends over those alone, with the slots' dynamic
features read from the observation: nothing of the pass grows with the number of
customers N. The rollout's PO decisions, the PO actor of the training pass and
`apply` (with rows embedded from the observation instead of gathered) all run it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxvrp.env.types import Observation
from jaxvrp.policy import features as feats
from jaxvrp.policy.features import Scales


def gather(rows: jax.Array, obs: Observation) -> jax.Array:
    """[T, K2, D]: the rows [N, D] of the customers in each of T observations' slots
    ([T, ...]), zeros in empty slots."""
    ids = jnp.clip(obs.customer_nodes - 1, 0, rows.shape[0] - 1)  # [T, K2]
    return jnp.where(obs.customer_mask[..., None], jnp.take(rows, ids, axis=0), 0.0)


def inputs(obs: Observation, s: Scales) -> tuple[jax.Array, ...]:
    """The per-decision inputs of `FastTrunk.decode` for T observations [T, ...], the
    candidates in slot order: (dyn [T, 7, K2], slot mask [T, K2], self [T, 6], depot
    [T, 3], vehicles [T, K1, 5], vehicle mask [T, K1])."""

    def one(o):
        return feats.dynamic_from_observation(o, s), o.customer_mask, *feats.shared_inputs(o, s)

    return jax.vmap(one)(obs)
