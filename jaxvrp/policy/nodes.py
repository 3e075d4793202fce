"""The FO pass: a decision over every customer in node order (the K2 = N view of the FO
expert and of the centralized critic).

The candidates are the per-episode tables (`EpisodeCache.actor`, [H, D/H, N]), shared by
every decision of the episode (so the training pass runs them as matrix products); each
decision adds the customers' dynamic features relative to the acting vehicle, computed
in node order from the cache, and masks the customers its observation does not hold.
Every part is linear in N: no [K2, N] comparison, no sort.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax

from jaxvrp.env.types import Observation
from jaxvrp.policy import features as feats
from jaxvrp.policy.features import Scales
from jaxvrp.policy.masks import node_mask

if TYPE_CHECKING:
    from jaxvrp.policy.network import EpisodeCache


def inputs(
    cache: EpisodeCache, obs: Observation, s: Scales, num_customers: int
) -> tuple[jax.Array, ...]:
    """The per-decision inputs of `FastTrunk.decode` for T observations [T, ...] of the
    episode of `cache`, the candidates in node order: (dyn [T, 7, N], customer mask
    [T, N], self [T, 6], depot [T, 3], vehicles [T, K1, 5], vehicle mask [T, K1])."""

    def one(o):
        dyn = feats.dynamic_in_node_order(cache.customer_xy, cache.ready, cache.due, o, s)
        return dyn, node_mask(o, num_customers), *feats.shared_inputs(o, s)

    return jax.vmap(one)(obs)
