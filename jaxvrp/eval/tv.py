"""The total-variation distance between a PO policy's action distribution and the FO
expert's on the states the PO policy visits (the paper's Theorem 1 quantity).

Both distributions are over node ids 0..N, the expert's over its full view, so its mass
on customers the PO policy cannot see counts. The PO policy's distribution is its
softmax whatever the decoding (greedy decoding picks its argmax).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from jaxvrp.env.dynamics import VRPTW
from jaxvrp.env.types import State
from jaxvrp.policy.model import ModelPolicy, PolicyModel, slot_nodes


def node_probabilities(logits: jax.Array, nodes: jax.Array, num_nodes: int) -> jax.Array:
    """[num_nodes]: the distribution softmax(`logits` [S]) moved from action slots onto
    the node ids `nodes` [S] (0 = depot). Masked slots (`finfo.min`) carry exactly 0."""
    probs = jax.nn.softmax(logits)
    return jnp.zeros((num_nodes,), probs.dtype).at[nodes].add(probs)


def tv_distance(p: jax.Array, q: jax.Array) -> jax.Array:
    """Total-variation distance 0.5 * sum |p - q| of two distributions over the last axis."""
    return 0.5 * jnp.sum(jnp.abs(p - q), axis=-1)


@dataclasses.dataclass(frozen=True)
class CompareWithExpert:
    """A rollout policy: acts as `policy` (a PO `ModelPolicy` recording its logits) and
    records, per decision, `tv` [], the TV distance between its distribution and the FO
    expert's over node ids. The expert only watches; it changes no decision."""

    policy: ModelPolicy
    expert: PolicyModel
    expert_params: Any

    def init_carry(self, state: State):
        expert_caches = jax.vmap(self.expert.init_cache, in_axes=(None, 0))(
            self.expert_params, state.instance
        )
        return self.policy.init_carry(state), expert_caches

    def __call__(self, key, state, timestep, carry):
        po_carry, expert_cache = carry
        node, info, po_carry = self.policy(key, state, timestep, po_carry)
        full = VRPTW(self.expert.env_config).observe_nodes(state)
        expert_logits, _ = self.expert.apply_cached(self.expert_params, expert_cache, full)
        num_nodes = state.status.shape[0] + 1
        p = node_probabilities(info["logits"], info["nodes"], num_nodes)
        q = node_probabilities(expert_logits, slot_nodes(full), num_nodes)
        return node, {"tv": tv_distance(p, q)}, (po_carry, expert_cache)
