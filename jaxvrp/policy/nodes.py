"""The FO pass: a decision over every customer in node order (the K2 = N view of the FO
expert and of the centralized critic).

The candidates are the per-episode tables (`EpisodeCache.actor`, [H, D/H, N]), shared by
every decision of the episode (so the training pass runs them as matrix products); each
decision adds the customers' dynamic features relative to the acting vehicle, in node
order, and masks the customers its observation does not hold. Five of the seven dynamic
features are an episode's number minus a decision's (`features.NodeDynamic`), so only
two per customer (distance, wait) are computed per decision. Every part is linear in
N: no [K2, N] comparison, no sort.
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
    episode of `cache`, the candidates in node order: (dynamic features as their linear
    parts, `NodeDynamic` (the episode's [5, N], the decisions' [T, 2, N]), customer mask
    [T, N], self [T, 6], depot [T, 3], vehicles [T, K1, 5], vehicle mask [T, K1])."""

    def one(o):
        varying = feats.node_varying(cache.customer_xy, cache.ready, o, s)
        mask = node_mask(o, num_customers)
        return varying, feats.node_ego(o, s), mask, *feats.shared_inputs(o, s)

    varying, ego, mask, *shared = jax.vmap(one)(obs)
    dyn = feats.NodeDynamic(cache.node_fixed, ego, varying, feats.dynamic_maps(s))
    return (dyn, mask, *shared)
