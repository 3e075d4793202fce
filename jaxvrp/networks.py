"""Flax (Linen) networks of the policy and critic (SPEC section 4).

Single-observation modules: `jax.vmap` them for batches. Both variants read only what
`jaxvrp.features` builds from the acting vehicle's observation, and mask every slot the
observation leaves empty with `finfo.min` before a softmax, so an empty slot weighs
exactly 0 and nothing it holds can reach the output.

- `TransformerTrunk`: tokens [self, depot, K1 vehicles, K2 customers], pre-LayerNorm
  transformer layers whose self-attention only attends to filled slots (masked k-NN
  attention), and a pointer head over [depot, customer slots].
- `FastTrunk`: every customer is embedded on its own (no mixing across customers) from
  its static features, once per episode (`encode`); each decision (`decode`) runs rounds
  of masked cross-attention from the acting vehicle's query over the depot, the observed
  vehicles and the observed customers, then the pointer head. A customer's dynamic
  features (relative position, times to its window) enter keys and values linearly, so
  they are applied on the query side: the score of customer j is
  q . K_j + (W_d^T q) . d_j and the read-out adds W_v^T sum_j w_j d_j, which never forms a
  [C, D] array per decision. `decode` works on any candidate order: slots (from an
  observation alone) or node order with a mask (from the per-episode cache).
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from jaxvrp import features as feats
from jaxvrp.config import ModelConfig
from jaxvrp.features import NUM_DEPOT, NUM_DYNAMIC, NUM_VEHICLE, Scales
from jaxvrp.types import Instance, Observation


def masked_fill(x: jax.Array, mask: jax.Array) -> jax.Array:
    """`x` where `mask` (True = valid), `finfo.min` elsewhere: exp underflows to exactly 0
    and a fully masked row stays finite (never NaN)."""
    return jnp.where(mask, x, jnp.finfo(x.dtype).min)


def pointer_logits(compat: jax.Array, mask: jax.Array, clip: float) -> jax.Array:
    """[A]: clip * tanh(compat) on valid slots, `finfo.min` on masked ones."""
    return masked_fill(clip * jnp.tanh(compat), mask)


def head_scores(keys: jax.Array, q: jax.Array, matmul: bool) -> jax.Array:
    """[H, C]: q_h . K[h, :, c] for keys [H, dh, C] and queries [H, dh].

    `matmul=False` writes it as dh fused multiply-adds, the fastest form for one query
    per episode (XLA:CPU runs the vmapped `einsum` as thousands of tiny matrix products);
    `matmul=True` uses `einsum`, which becomes real matrix products (and cheap gradients)
    when many queries share the keys, as in the training pass over a whole episode.
    """
    if matmul:
        return jnp.einsum("hdc,hd->hc", keys, q)
    out = keys[:, 0] * q[:, 0, None]
    for j in range(1, keys.shape[1]):
        out = out + keys[:, j] * q[:, j, None]
    return out


def head_read(w: jax.Array, values: jax.Array) -> jax.Array:
    """[H, dh]: sum_c w[h, c] V[h, :, c] for weights [H, C] and values [H, dh, C]."""
    return jnp.einsum("hc,hdc->hd", w, values)


class FeedForward(nn.Module):
    """Position-wise two-layer MLP (ReLU), back to the input width."""

    hidden: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h = nn.relu(nn.Dense(self.hidden, name="hidden")(x))
        return nn.Dense(x.shape[-1], name="output")(h)


class ValueHead(nn.Module):
    """[] value from a context vector."""

    width: int

    @nn.compact
    def __call__(self, ctx: jax.Array) -> jax.Array:
        h = nn.relu(nn.Dense(self.width, name="hidden")(ctx))
        return nn.Dense(1, name="output")(h)[0]


class MaskedSelfAttention(nn.Module):
    """Multi-head self-attention over [T, D] tokens; keys restricted to `mask` [T]."""

    num_heads: int

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        t, d = x.shape
        h = self.num_heads
        qkv = nn.Dense(3 * d, name="qkv")(x).reshape(t, 3, h, d // h)
        q, k, v = qkv[:, 0], qkv[:, 1], qkv[:, 2]
        scores = jnp.einsum("qhd,khd->hqk", q, k) / math.sqrt(d // h)
        weights = jax.nn.softmax(masked_fill(scores, mask[None, None, :]), axis=-1)
        out = jnp.einsum("hqk,khd->qhd", weights, v).reshape(t, d)
        return nn.Dense(d, name="out")(out)


class TransformerTrunk(nn.Module):
    """Masked self-attention over the observed token set at every decision.

    Returns (compat [1+K2] over [depot, customer slots], context [2D]).
    """

    config: ModelConfig
    with_pointer: bool = True

    @nn.compact
    def __call__(self, self_in, depot_in, veh_in, veh_mask, cust_in, cust_mask):
        cfg = self.config
        d = cfg.embed_dim
        # Empty slots hold zeros already; zeroing them here keeps any garbage finite.
        veh_in = jnp.where(veh_mask[:, None], veh_in, 0.0)
        cust_in = jnp.where(cust_mask[:, None], cust_in, 0.0)
        k1 = veh_in.shape[0]
        x = jnp.concatenate(
            [
                nn.Dense(d, name="embed_self")(self_in)[None],
                nn.Dense(d, name="embed_depot")(depot_in)[None],
                nn.Dense(d, name="embed_vehicle")(veh_in),
                nn.Dense(d, name="embed_customer")(cust_in),
            ]
        )  # [T, D], T = 2 + K1 + K2
        valid = jnp.concatenate([jnp.ones((2,), bool), veh_mask, cust_mask])
        for i in range(cfg.num_layers):
            x = x + MaskedSelfAttention(cfg.num_heads, name=f"attention_{i}")(
                nn.LayerNorm(name=f"norm_attention_{i}")(x), valid
            )
            x = x + FeedForward(cfg.ff_dim, name=f"ff_{i}")(nn.LayerNorm(name=f"norm_ff_{i}")(x))
        x = nn.LayerNorm(name="norm_out")(x)
        pooled = jnp.sum(jnp.where(valid[:, None], x, 0.0), axis=0) / jnp.sum(valid)
        ctx = jnp.concatenate([x[0], pooled])
        if not self.with_pointer:
            return None, ctx
        query = nn.Dense(d, name="pointer_query")(ctx)
        targets = jnp.concatenate([x[1:2], x[2 + k1 :]])  # depot, customer slots
        keys = nn.Dense(d, name="pointer_key")(targets)
        return keys @ query / math.sqrt(d), ctx


class FastTrunk(nn.Module):
    """Per-episode customer embeddings, then masked cross-attention per decision."""

    config: ModelConfig
    with_pointer: bool = True
    matmul: bool = False  # contraction kernels for many queries per episode (training)

    def setup(self):
        cfg = self.config
        d, layers = cfg.embed_dim, cfg.num_layers
        self.static_embed = nn.Dense(d)
        self.static_norm = nn.LayerNorm()
        self.static_ff = FeedForward(cfg.ff_dim)
        self.static_out_norm = nn.LayerNorm()
        # Keys and values of every round (+ the pointer keys), from the embedding alone;
        # separate layers, since slices of one fused projection cost copies in backward.
        self.static_proj = [nn.Dense(d) for _ in range(2 * layers + int(self.with_pointer))]
        self.context_embed = nn.Dense(d)
        self.query_norm = [nn.LayerNorm() for _ in range(layers)]
        self.query_proj = [nn.Dense(d) for _ in range(layers)]
        # Tokens whose keys and values are linear in a few raw features, applied on the
        # query side (see `linear_scores`): customers' dynamic part, vehicles, the depot.
        mm = self.matmul
        self.dyn_kv = [LinearTokens(NUM_DYNAMIC, d, mm, bias=False) for _ in range(layers)]
        self.vehicle_kv = [LinearTokens(NUM_VEHICLE, d, mm) for _ in range(layers)]
        self.depot_kv = [LinearTokens(NUM_DEPOT, d, mm) for _ in range(layers)]
        self.attn_out = [nn.Dense(d) for _ in range(layers)]
        # One feed-forward block after the last round (an attention-model decoder has
        # none): per-round blocks would triple the cost of a decision.
        self.ff_norm = nn.LayerNorm()
        self.ff = FeedForward(cfg.ff_dim)
        self.out_norm = nn.LayerNorm()
        if self.with_pointer:
            self.pointer_query = nn.Dense(d)
            self.pointer_dyn = LinearTokens(NUM_DYNAMIC, d, mm, bias=False, value=False)
            self.pointer_depot = LinearTokens(NUM_DEPOT, d, mm, value=False)

    def encode(self, static_in: jax.Array) -> tuple[jax.Array, ...]:
        """2L (+1) arrays [H, D/H, C]: keys and values of every round (and the pointer
        keys) of each customer, from its static features [C, 6] alone. Separate arrays
        with the candidates on the minor axis: the layout XLA:CPU reads fastest at each
        decision (slicing one stacked array would copy it under vmap)."""
        cfg = self.config
        c = static_in.shape[0]
        h = cfg.num_heads
        e = self.static_embed(static_in)
        e = e + self.static_ff(self.static_norm(e))
        e = self.static_out_norm(e)
        shape = (c, h, cfg.embed_dim // h)
        return tuple(jnp.transpose(p(e).reshape(shape), (1, 2, 0)) for p in self.static_proj)

    def decode(self, table, dyn_in, cust_mask, self_in, depot_in, veh_in, veh_mask):
        """Cross-attention rounds over the candidates of `table` (2L (+1) x [H, D/H, C])
        with dynamic features `dyn_in` [7, C] (feature-major) and validity `cust_mask`
        [C]; the depot (`depot_in` [3]) and the observed vehicles (`veh_in` [K1, 5],
        `veh_mask` [K1]) are attended to as well.

        Returns (customer compat [C], depot compat [], context [D]); the compat values
        are None without a pointer head.
        """
        cfg = self.config
        d, h = cfg.embed_dim, cfg.num_heads
        dh = d // h
        dyn_in = jnp.where(cust_mask[None, :], dyn_in, 0.0)
        veh_in = jnp.where(veh_mask[None, :], veh_in.T, 0.0)  # [5, K1]
        depot_in = depot_in[:, None]  # [3, 1]
        k1 = veh_in.shape[1]
        mask = jnp.concatenate([jnp.ones((1,), bool), veh_mask, cust_mask])  # [1+K1+C]
        ctx = self.context_embed(self_in)  # [D]
        for i in range(cfg.num_layers):
            q = self.query_proj[i](self.query_norm[i](ctx)).reshape(h, dh)
            scores = jnp.concatenate(
                [
                    self.depot_kv[i].scores(depot_in, q),
                    self.vehicle_kv[i].scores(veh_in, q),
                    head_scores(table[2 * i], q, self.matmul) + self.dyn_kv[i].scores(dyn_in, q),
                ],
                axis=1,
            ) / math.sqrt(dh)  # [H, 1+K1+C]
            w = jax.nn.softmax(masked_fill(scores, mask[None, :]), axis=-1)
            w_dep, w_veh, w_cust = w[:, :1], w[:, 1 : 1 + k1], w[:, 1 + k1 :]
            read = (
                self.depot_kv[i].read(depot_in, w_dep)
                + self.vehicle_kv[i].read(veh_in, w_veh)
                + head_read(w_cust, table[2 * i + 1])
                + self.dyn_kv[i].read(dyn_in, w_cust)
            )  # [H, D/H]
            ctx = ctx + self.attn_out[i](read.reshape(d))
        ctx = ctx + self.ff(self.ff_norm(ctx))
        ctx = self.out_norm(ctx)
        if not self.with_pointer:
            return None, None, ctx
        q = self.pointer_query(ctx).reshape(1, d)  # one head
        ptr_keys = table[2 * cfg.num_layers].reshape(1, d, -1)  # [1, D, C]
        cust = head_scores(ptr_keys, q, self.matmul) + self.pointer_dyn.scores(dyn_in, q)
        depot = self.pointer_depot.scores(depot_in, q)
        return cust[0] / math.sqrt(d), depot[0, 0] / math.sqrt(d), ctx


class LinearTokens(nn.Module):
    """Tokens whose key and value are affine in F raw features: k_i = W_k^T x_i + b_k.

    Scores and read-outs are computed on the query side, q . k_i = (W_k q) . x_i + q . b_k
    and sum_i w_i v_i = W_v^T (sum_i w_i x_i) + b_v sum_i w_i, so no [n, D] array is ever
    formed per decision (it would dominate the cost of a decision and, in the backward
    pass, the copies of its weight gradient). Tokens are feature-major, x [F, n].
    """

    features: int
    dim: int
    matmul: bool = False  # see `head_scores`
    bias: bool = True
    value: bool = True

    def setup(self):
        init = nn.initializers.lecun_normal()
        self.w_key = self.param("key_kernel", init, (self.features, self.dim))
        if self.bias:
            self.b_key = self.param("key_bias", nn.initializers.zeros, (self.dim,))
        if self.value:
            self.w_value = self.param("value_kernel", init, (self.features, self.dim))
            if self.bias:
                self.b_value = self.param("value_bias", nn.initializers.zeros, (self.dim,))

    def scores(self, x: jax.Array, q: jax.Array) -> jax.Array:
        """[H, n]: per-head q_h . k_i,h for tokens x [F, n] and queries q [H, dh]."""
        h, dh = q.shape
        u = jnp.einsum("fhd,hd->hf", self.w_key.reshape(-1, h, dh), q)  # [H, F]
        if self.matmul:
            out = u @ x
        else:  # F fused multiply-adds
            out = u[:, 0, None] * x[0][None, :]
            for f in range(1, self.features):
                out = out + u[:, f, None] * x[f][None, :]
        if self.bias:
            out = out + jnp.sum(self.b_key.reshape(h, dh) * q, axis=1)[:, None]
        return out

    def read(self, x: jax.Array, w: jax.Array) -> jax.Array:
        """[H, dh]: sum_i w[h, i] v_i,h for tokens x [F, n] and weights w [H, n]."""
        h, _ = w.shape
        z = jnp.einsum("hn,fn->hf", w, x)  # [H, F]
        out = jnp.einsum("hf,fhd->hd", z, self.w_value.reshape(self.features, h, -1))
        if self.bias:
            out = out + jnp.sum(w, axis=1)[:, None] * self.b_value.reshape(h, -1)
        return out


@struct.dataclass
class EpisodeCache:
    """What `fast` computes once per episode, in node order (customer j at row j-1)."""

    actor: tuple[jax.Array, ...]  # 2L+1 x [H, D/H, N] float32: keys, values, pointer keys
    critic: tuple[jax.Array, ...] | None  # 2L x [H, D/H, N] (share_value=False), else None
    customer_xy: jax.Array  # [N, 2] float32, km
    ready: jax.Array  # [N] float32, minutes
    due: jax.Array  # [N] float32, minutes


class PolicyNetwork(nn.Module):
    """Policy (pointer) head and value head over one observation, either variant.

    `__call__(obs)` needs nothing but the observation (the SPEC section 7 contract);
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
        self.value_head = ValueHead(cfg.embed_dim)

    def __call__(self, obs: Observation) -> tuple[jax.Array, jax.Array]:
        """(logits [1+K2], value []) from the observation alone."""
        s = self.scales
        if self.config.variant == "transformer":
            return self._transformer(obs)
        static = feats.static_from_observation(obs, s)
        dyn = feats.dynamic_from_observation(obs, s)
        tables = {
            "actor": self.actor.encode(static),
            "critic": None if self.critic is None else self.critic.encode(static),
        }
        return self._fast(tables, dyn, obs.customer_mask, obs, None)

    def encode(self, instance: Instance) -> EpisodeCache | None:
        """The per-episode cache of "fast" (each customer's keys/values from its own
        static features only); None for "transformer", which has nothing to cache."""
        if self.config.variant == "transformer":
            return None
        static = feats.static_from_instance(instance, self.scales)
        return EpisodeCache(
            actor=self.actor.encode(static),
            critic=None if self.critic is None else self.critic.encode(static),
            customer_xy=instance.customer_xy,
            ready=instance.ready,
            due=instance.due,
        )

    def decode(self, cache: EpisodeCache | None, obs: Observation) -> tuple[jax.Array, jax.Array]:
        """(logits [1+K2], value []) using the per-episode cache of `encode`. Customers
        outside the observation's slots are masked out before any softmax."""
        if self.config.variant == "transformer":
            return self._transformer(obs)
        s = self.scales
        dyn = feats.dynamic_in_node_order(cache.customer_xy, cache.ready, cache.due, obs, s)
        mask = feats.node_mask(obs, self.num_customers)
        tables = {"actor": cache.actor, "critic": cache.critic}
        return self._fast(tables, dyn, mask, obs, obs.customer_nodes)

    def _shared_inputs(self, obs):
        """(self [6], depot [3], vehicles [K1, 5], vehicle mask [K1]) of both variants."""
        s = self.scales
        vehicles = feats.vehicle_inputs(obs, s)
        return feats.self_inputs(obs, s), feats.depot_inputs(obs, s), vehicles, obs.vehicle_mask

    def _fast(self, tables, dyn, cust_mask, obs, slot_nodes):
        rest = self._shared_inputs(obs)
        cust, depot, ctx = self.actor.decode(tables["actor"], dyn, cust_mask, *rest)
        if slot_nodes is not None:  # node order -> slot order
            cust = jnp.take(cust, jnp.maximum(slot_nodes - 1, 0), mode="clip")
        if self.critic is not None:
            _, _, ctx = self.critic.decode(tables["critic"], dyn, cust_mask, *rest)
        compat = jnp.concatenate([depot[None], cust])
        logits = pointer_logits(compat, obs.action_mask, self.config.clip)
        return logits, self.value_head(ctx)

    def _transformer(self, obs):
        customers = feats.customer_inputs(obs, self.scales)
        inputs = (*self._shared_inputs(obs), customers, obs.customer_mask)
        compat, ctx = self.actor(*inputs)
        if self.critic is not None:
            _, ctx = self.critic(*inputs)
        logits = pointer_logits(compat, obs.action_mask, self.config.clip)
        return logits, self.value_head(ctx)
