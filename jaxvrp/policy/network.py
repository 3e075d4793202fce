"""The policy / critic network over observations, either variant (`fast`, `transformer`):
`PolicyNetwork`, and `EpisodeCache`, what the `fast` variant computes once per episode.

Single-episode modules (`jax.vmap` them for batches). Both variants read only what
`jaxvrp.policy.features` builds from the acting vehicle's observation, and mask every
slot the observation leaves empty with `finfo.min` before a softmax, so an empty slot
weighs exactly 0 and nothing it holds can reach the output. The logits carry
`jaxvrp.policy.masks.action_mask`: the observation's, with the depot guard.

A `fast` decision runs one of two passes, by the observation's buffer:

- over its own slots (`jaxvrp.policy.slots`; K2 < N, a PO view): the cached rows of the
  observed customers are gathered, so its cost does not grow with N;
- over every customer in node order (`jaxvrp.policy.nodes`; K2 = N, the FO view of the
  expert and the critic), the per-episode tables shared by every decision: linear in N.
The same numbers either way, up to float rounding.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from jaxvrp.env.padding import present_customers
from jaxvrp.env.types import Instance, Observation
from jaxvrp.policy import features as feats
from jaxvrp.policy import nodes, slots
from jaxvrp.policy.config import ModelConfig
from jaxvrp.policy.fast import FastTrunk
from jaxvrp.policy.features import Scales
from jaxvrp.policy.layers import ValueHead, compute_dtype, pointer_logits
from jaxvrp.policy.masks import action_mask
from jaxvrp.policy.transformer import TransformerTrunk


@struct.dataclass
class EpisodeCache:
    """What `fast` computes once per episode, in node order (customer j at row j-1)."""

    # 2L+1 x [H, D/H, N] float32, L = decoder_layers: keys, values, pointer keys
    actor: tuple[jax.Array, ...]
    critic: tuple[jax.Array, ...] | None  # 2L x [H, D/H, N] (share_value=False), else None
    # The same numbers one row per customer, for the decisions over K2 < N slots
    # (`FastTrunk.encode_rows`); a jitted rollout drops the layout it never reads.
    actor_rows: tuple[jax.Array, ...]  # 2L+1 x [N, D] float32
    critic_rows: tuple[jax.Array, ...] | None  # 2L x [N, D] (share_value=False), else None
    customer_xy: jax.Array  # [N, 2] float32, km
    ready: jax.Array  # [N] float32, minutes
    node_fixed: jax.Array  # [5, N] float32: `features.NodeDynamic.fixed` of the episode


class PolicyNetwork(nn.Module):
    """Policy (pointer) head and value head over observations, either variant.

    `__call__(obs)` needs nothing but the observation (the public `apply` contract);
    `encode(instance)` + `decode(cache, obs)` is the same function of the observation
    for `fast`, with the per-customer part computed once per episode (for `transformer`
    there is nothing to cache and `decode` is `__call__`). With `share_value=False` the
    value head reads a critic trunk of its own.
    """

    config: ModelConfig  # resolved: variant "fast" or "transformer"
    scales: Scales
    num_customers: int
    matmul: bool = False  # "fast": kernels for many decisions per episode (training)

    def setup(self):
        cfg = self.config
        if cfg.variant == "fast":
            self.actor = FastTrunk(cfg, matmul=self.matmul)
            critic = FastTrunk(cfg, with_pointer=False, matmul=self.matmul)
        else:
            self.actor = TransformerTrunk(cfg)
            critic = TransformerTrunk(cfg, with_pointer=False)
        self.critic = None if cfg.share_value else critic
        self.value_head = ValueHead(cfg.embed_dim, compute_dtype(cfg.matmul_dtype))

    def __call__(self, obs: Observation) -> tuple[jax.Array, jax.Array]:
        """(logits [1+K2], value []) from the observation alone."""
        if self.config.variant == "transformer":
            return self._transformer(obs)
        # The slot pass with each slot's rows embedded from the observation itself
        # (empty slots zeroed before any layer: 0 * NaN would be NaN).
        static = feats.static_from_observation(obs, self.scales)
        static = jnp.where(obs.customer_mask[:, None], static, 0.0)

        def rows(trunk):
            return None if trunk is None else tuple(r[None] for r in trunk.encode_rows(static))

        tables = {"actor": rows(self.actor), "critic": rows(self.critic)}
        many = jax.tree.map(lambda x: x[None], obs)
        logits, values = self._fast(tables, slots.inputs(many, self.scales), many, None, True)
        return logits[0], values[0]

    def encode(self, instance: Instance) -> EpisodeCache | None:
        """The per-episode cache of "fast" (each customer's keys/values from its own
        static features only); None for "transformer", which has nothing to cache."""
        if self.config.variant == "transformer":
            return None
        static = feats.static_from_instance(instance, self.scales)
        actor = self.actor.encode_rows(static)
        critic = None if self.critic is None else self.critic.encode_rows(static)
        return EpisodeCache(
            actor=self.actor.tables(actor),
            critic=None if critic is None else self.critic.tables(critic),
            actor_rows=actor,
            critic_rows=critic,
            customer_xy=instance.customer_xy,
            ready=instance.ready,
            node_fixed=feats.node_fixed(
                instance.customer_xy,
                instance.ready,
                instance.due,
                present_customers(instance),
                self.scales,
            ),
        )

    def decode(self, cache: EpisodeCache | None, obs: Observation) -> tuple[jax.Array, jax.Array]:
        """(logits [1+K2], value []) of one observation using the per-episode cache of
        `encode`: `decode_many` of one decision."""
        logits, values = self.decode_many(cache, jax.tree.map(lambda x: x[None], obs))
        return logits[0], values[0]

    def decode_many(
        self, cache: EpisodeCache | None, obs: Observation
    ) -> tuple[jax.Array, jax.Array]:
        """(logits [T, 1+K2], values [T]) of T observations [T, ...] of the episode of
        `cache`: the slot pass for a buffer of K2 < N slots, the node pass for K2 = N."""
        if self.config.variant == "transformer":
            return jax.vmap(self._transformer)(obs)
        if self._over_slots(obs):
            tables = {"actor": cache.actor_rows, "critic": cache.critic_rows}
            tables = jax.tree.map(lambda rows: slots.gather(rows, obs), tables)
            return self._fast(tables, slots.inputs(obs, self.scales), obs, None, True)
        tables = {"actor": cache.actor, "critic": cache.critic}
        inputs = nodes.inputs(cache, obs, self.scales, self.num_customers)
        return self._fast(tables, inputs, obs, obs.customer_nodes, False)

    def decode_pair(
        self, cache: EpisodeCache | None, obs: Observation, critic_obs: Observation
    ) -> tuple[jax.Array, jax.Array]:
        """(logits [T, 1+K2] of `obs`, values [T] of `critic_obs`): the policy on one view
        and the centralized critic on another (the FO view) of the same T states. The
        policy's pass as `decode_many` (its own slots for a PO view); the critic's over
        every customer, without the pointer head."""
        if self.config.variant == "transformer":
            return jax.vmap(self._transformer)(obs)[0], jax.vmap(self._transformer)(critic_obs)[1]
        logits, _ = self.decode_many(cache, obs)
        trunk = self.actor if self.critic is None else self.critic
        table = cache.actor if self.critic is None else cache.critic
        critic_in = nodes.inputs(cache, critic_obs, self.scales, self.num_customers)
        _, _, ctx = trunk.decode(table, *critic_in, pointer=False)
        return logits, jax.vmap(self.value_head)(ctx)

    def _over_slots(self, obs: Observation) -> bool:
        """A decision over the observation's own slots (its buffer K2 < N)."""
        return obs.customer_nodes.shape[-1] < self.num_customers

    def _fast(self, tables, inputs, obs, slot_nodes, rows):
        """T decisions: `inputs` as `slots.inputs` or `nodes.inputs` give them, obs
        [T, ...], slot_nodes [T, K2] (the node behind each slot, when the candidates
        are in node order) or None; `rows`: the tables are per-decision cache rows."""
        cust, depot, ctx = self.actor.decode(tables["actor"], *inputs, rows=rows)
        if self.critic is not None:
            _, _, ctx = self.critic.decode(tables["critic"], *inputs, rows=rows)
        return self._logits(cust, depot, obs, slot_nodes), jax.vmap(self.value_head)(ctx)

    def _logits(self, cust, depot, obs, slot_nodes):
        """[T, 1+K2] pointer logits from customer compat [T, C] and depot compat [T]."""
        if slot_nodes is not None:  # node order -> slot order
            cust = jnp.take_along_axis(cust, jnp.clip(slot_nodes - 1, 0, cust.shape[1] - 1), 1)
        compat = jnp.concatenate([depot[:, None], cust], axis=1)
        return pointer_logits(compat, jax.vmap(self._action_mask)(obs), self.config.clip)

    def _action_mask(self, obs: Observation) -> jax.Array:
        return action_mask(obs, self.scales.speed, self.config.depot_guard)

    def _transformer(self, obs):
        customers = feats.customer_inputs(obs, self.scales)
        inputs = (*feats.shared_inputs(obs, self.scales), customers, obs.customer_mask)
        compat, ctx = self.actor(*inputs)
        if self.critic is not None:
            _, ctx = self.critic(*inputs)
        logits = pointer_logits(compat, self._action_mask(obs), self.config.clip)
        return logits, self.value_head(ctx)
