"""Flax (Linen) networks of the policy and critic (SPEC section 4).

Single-observation modules: `jax.vmap` them for batches. Both variants read only what
`jaxvrp.policy.features` builds from the acting vehicle's observation, and mask every slot the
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

import functools
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from jaxvrp.env.types import Instance, Observation
from jaxvrp.policy import features as feats
from jaxvrp.policy.config import ModelConfig
from jaxvrp.policy.features import NUM_DEPOT, NUM_DYNAMIC, NUM_VEHICLE, Scales


def masked_fill(x: jax.Array, mask: jax.Array) -> jax.Array:
    """`x` where `mask` (True = valid), `finfo.min` elsewhere: exp underflows to exactly 0
    and a fully masked row stays finite (never NaN)."""
    return jnp.where(mask, x, jnp.finfo(x.dtype).min)


def pointer_logits(compat: jax.Array, mask: jax.Array, clip: float) -> jax.Array:
    """[A]: clip * tanh(compat) on valid slots, `finfo.min` on masked ones."""
    return masked_fill(clip * jnp.tanh(compat), mask)


def compute_dtype(name: str):
    """`ModelConfig.matmul_dtype` as the dtype of the products' inputs (None: float32)."""
    return None if name == "float32" else jnp.dtype(name)


def matmul(a: jax.Array, b: jax.Array, dtype=None) -> jax.Array:
    """a @ b; with `dtype` (bfloat16) its inputs rounded to it, the products summed and
    returned in float32."""
    if dtype is None:
        return a @ b
    return jnp.matmul(a.astype(dtype), b.astype(dtype), preferred_element_type=jnp.float32)


def einsum(spec: str, a: jax.Array, b: jax.Array, dtype=None) -> jax.Array:
    """`jnp.einsum` of two operands, in `dtype` with float32 sums as `matmul`."""
    if dtype is None:
        return jnp.einsum(spec, a, b)
    return jnp.einsum(spec, a.astype(dtype), b.astype(dtype), preferred_element_type=jnp.float32)


class Dense(nn.Module):
    """`nn.Dense`'s layer (the same parameters: kernel [in, out], bias [out], float32,
    the same initialisers) whose product runs in `dtype` (None: float32) with float32
    sums (`matmul`)."""

    features: int
    dtype: Any = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features), jnp.float32
        )
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        return matmul(x, kernel, self.dtype) + bias


def head_scores(keys: jax.Array, q: jax.Array, matmul: bool, dtype=None) -> jax.Array:
    """[T, H, C]: q[t, h] . K[h, :, c] for keys [H, dh, C] and queries [T, H, dh].

    `matmul=False` writes it as dh fused multiply-adds, the fastest form for one query
    per episode (XLA:CPU runs the vmapped `einsum` as thousands of tiny matrix products);
    `matmul=True` uses per-head matrix products, which pay (with cheap gradients) when
    many queries share the keys, as in the training pass over a whole episode.
    """
    if matmul:
        return jnp.swapaxes(einsum("htd,hdc->htc", jnp.swapaxes(q, 0, 1), keys, dtype), 0, 1)
    out = keys[None, :, 0] * q[:, :, 0, None]
    for j in range(1, keys.shape[1]):
        out = out + keys[None, :, j] * q[:, :, j, None]
    return out


def head_read(w: jax.Array, values: jax.Array, matmul: bool, dtype=None) -> jax.Array:
    """[T, H, dh]: sum_c w[t, h, c] V[h, :, c] for weights [T, H, C] and values [H, dh, C]."""
    if matmul:
        return jnp.swapaxes(einsum("htc,hdc->htd", jnp.swapaxes(w, 0, 1), values, dtype), 0, 1)
    return einsum("thc,hdc->thd", w, values, dtype)


def row_scores(keys: jax.Array, q: jax.Array) -> jax.Array:
    """[T, H, C]: `head_scores` for keys one row per candidate, [C, H, dh] (the layout
    of gathered cache rows): dh fused multiply-adds, with no transpose of the keys (a
    `jnp.sum` over dh is 14x slower on XLA:CPU under vmap)."""
    out = keys[None, :, :, 0] * q[:, None, :, 0]  # dh fused multiply-adds, [T, C, H]
    for j in range(1, keys.shape[2]):
        out = out + keys[None, :, :, j] * q[:, None, :, j]
    return jnp.swapaxes(out, 1, 2)


UNROLL_CANDIDATES = 64  # `row_read` unrolls up to this many candidates


def row_read(w: jax.Array, values: jax.Array) -> jax.Array:
    """[T, H, dh]: `head_read` for values one row per candidate, [C, H, dh]: C fused
    multiply-adds (on XLA:CPU at C = 20 under vmap 5x faster than the batched matrix
    product and 60x than a `jnp.sum` over C), a matrix product above
    `UNROLL_CANDIDATES`."""
    if values.shape[0] > UNROLL_CANDIDATES:
        return jnp.einsum("thc,chd->thd", w, values)
    out = w[:, :, 0, None] * values[None, 0]
    for c in range(1, values.shape[0]):
        out = out + w[:, :, c, None] * values[None, c]
    return out


class FeedForward(nn.Module):
    """Position-wise two-layer MLP (ReLU), back to the input width."""

    hidden: int
    dtype: Any = None  # of the products (`Dense`)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h = nn.relu(Dense(self.hidden, self.dtype, name="hidden")(x))
        return Dense(x.shape[-1], self.dtype, name="output")(h)


class ValueHead(nn.Module):
    """[] value from a context vector."""

    width: int
    dtype: Any = None  # of the products (`Dense`)

    @nn.compact
    def __call__(self, ctx: jax.Array) -> jax.Array:
        h = nn.relu(Dense(self.width, self.dtype, name="hidden")(ctx))
        return Dense(1, self.dtype, name="output")(h)[0]


class MaskedSelfAttention(nn.Module):
    """Multi-head self-attention over [T, D] tokens; keys restricted to `mask` [T]."""

    num_heads: int
    dtype: Any = None  # of the products (`Dense`)

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        t, d = x.shape
        h, dt = self.num_heads, self.dtype
        qkv = Dense(3 * d, dt, name="qkv")(x).reshape(t, 3, h, d // h)
        # Heads first ([H, T, dh]): the batched products then need no transposes
        # (reading the values into [T, H, dh] directly cost a third of the layer).
        q, k, v = (jnp.swapaxes(qkv[:, i], 0, 1) for i in range(3))
        scores = einsum("hqd,hkd->hqk", q, k, dt) / math.sqrt(d // h)
        weights = jax.nn.softmax(masked_fill(scores, mask[None, None, :]), axis=-1)
        out = einsum("hqk,hkd->hqd", weights, v, dt)
        return Dense(d, dt, name="out")(jnp.swapaxes(out, 0, 1).reshape(t, d))


class TransformerTrunk(nn.Module):
    """Masked self-attention over the observed token set at every decision.

    Returns (compat [1+K2] over [depot, customer slots], context [2D]).
    """

    config: ModelConfig
    with_pointer: bool = True

    @nn.compact
    def __call__(self, self_in, depot_in, veh_in, veh_mask, cust_in, cust_mask):
        cfg = self.config
        d, dt = cfg.embed_dim, compute_dtype(cfg.matmul_dtype)
        # Empty slots hold zeros already; zeroing them here keeps any garbage finite.
        veh_in = jnp.where(veh_mask[:, None], veh_in, 0.0)
        cust_in = jnp.where(cust_mask[:, None], cust_in, 0.0)
        k1 = veh_in.shape[0]
        x = jnp.concatenate(
            [
                Dense(d, dt, name="embed_self")(self_in)[None],
                Dense(d, dt, name="embed_depot")(depot_in)[None],
                Dense(d, dt, name="embed_vehicle")(veh_in),
                Dense(d, dt, name="embed_customer")(cust_in),
            ]
        )  # [T, D], T = 2 + K1 + K2
        valid = jnp.concatenate([jnp.ones((2,), bool), veh_mask, cust_mask])
        for i in range(cfg.num_layers):
            x = x + MaskedSelfAttention(cfg.num_heads, dt, name=f"attention_{i}")(
                nn.LayerNorm(name=f"norm_attention_{i}")(x), valid
            )
            x = x + FeedForward(cfg.ff_dim, dt, name=f"ff_{i}")(
                nn.LayerNorm(name=f"norm_ff_{i}")(x)
            )
        x = nn.LayerNorm(name="norm_out")(x)
        pooled = jnp.sum(jnp.where(valid[:, None], x, 0.0), axis=0) / jnp.sum(valid)
        ctx = jnp.concatenate([x[0], pooled])
        if not self.with_pointer:
            return None, ctx
        query = Dense(d, dt, name="pointer_query")(ctx)
        targets = jnp.concatenate([x[1:2], x[2 + k1 :]])  # depot, customer slots
        keys = Dense(d, dt, name="pointer_key")(targets)
        return matmul(keys, query, dt) / math.sqrt(d), ctx


class FastTrunk(nn.Module):
    """Per-episode customer embeddings, then masked cross-attention per decision.

    `decode` takes T decisions at once (a leading axis on every per-decision input;
    T = 1 in a rollout): the T queries of one episode share its per-customer tables,
    so with `matmul` the table products become per-head matrix products.
    """

    config: ModelConfig
    with_pointer: bool = True
    matmul: bool = False  # contraction kernels for many queries per episode (training)

    def setup(self):
        cfg = self.config
        d, layers = cfg.embed_dim, cfg.decoder_layers
        dt = self.dtype
        self.static_embed = Dense(d, dt)
        self.static_norm = [nn.LayerNorm() for _ in range(cfg.num_layers)]
        self.static_ff = [FeedForward(cfg.ff_dim, dt) for _ in range(cfg.num_layers)]
        self.static_out_norm = nn.LayerNorm()
        # Keys and values of every round (+ the pointer keys), from the embedding alone;
        # separate layers, since slices of one fused projection cost copies in backward.
        self.static_proj = [Dense(d, dt) for _ in range(2 * layers + int(self.with_pointer))]
        self.context_embed = Dense(d, dt)
        self.query_norm = [nn.LayerNorm() for _ in range(layers)]
        self.query_proj = [Dense(d, dt) for _ in range(layers)]
        # Keys and values linear in a few raw features, applied on the query side
        # (`LinearTokens`): the customers' dynamic part, and the other tokens (the depot
        # and the vehicles, one set).
        h, mm = cfg.num_heads, self.matmul
        self.dynamic_kv = [LinearTokens(NUM_DYNAMIC, d, h, mm, dtype=dt) for _ in range(layers)]
        self.other_kv = [LinearTokens(NUM_OTHER, d, h, mm, dtype=dt) for _ in range(layers)]
        self.attn_out = [Dense(d, dt) for _ in range(layers)]
        # One feed-forward block after the last round (an attention-model decoder has
        # none): per-round blocks would triple the cost of a decision.
        self.ff_norm = nn.LayerNorm()
        self.ff = FeedForward(cfg.ff_dim, dt)
        self.out_norm = nn.LayerNorm()
        if self.with_pointer:
            self.pointer_query = Dense(d, dt)
            self.pointer_dynamic = LinearTokens(NUM_DYNAMIC, d, 1, mm, value=False, dtype=dt)
            self.pointer_other = LinearTokens(NUM_OTHER, d, 1, mm, value=False, dtype=dt)

    @property
    def dtype(self):
        """Of the matrix products (`ModelConfig.matmul_dtype`; None: float32)."""
        return compute_dtype(self.config.matmul_dtype)

    def encode(self, static_in: jax.Array) -> tuple[jax.Array, ...]:
        """2L (+1) arrays [H, D/H, C]: keys and values of every round (and the pointer
        keys) of each customer, from its static features [C, 6] alone. Separate arrays
        with the candidates on the minor axis: the layout XLA:CPU reads fastest at each
        decision (slicing one stacked array would copy it under vmap)."""
        return self.tables(self.encode_rows(static_in))

    def encode_rows(self, static_in: jax.Array) -> tuple[jax.Array, ...]:
        """2L (+1) arrays [C, D]: the same keys and values as `encode`, one row per
        customer (each head's D/H columns together): the layout in which a decision
        gathers its K2 observed customers, one contiguous row each (gathering columns
        of the `encode` layout cost O(C) per decision). Separate arrays: slices of one
        gathered [K2, (2L (+1)) D] array were copied before use."""
        e = self.static_embed(static_in)
        for norm, ff in zip(self.static_norm, self.static_ff, strict=True):
            e = e + ff(norm(e))
        e = self.static_out_norm(e)
        return tuple(p(e) for p in self.static_proj)

    def tables(self, rows: tuple[jax.Array, ...]) -> tuple[jax.Array, ...]:
        """`encode`'s arrays [H, D/H, C] from `encode_rows`' rows [C, D]."""
        h = self.config.num_heads
        return tuple(jnp.transpose(r.reshape(r.shape[0], h, -1), (1, 2, 0)) for r in rows)

    def decode(self, table, dyn_in, cust_mask, self_in, depot_in, veh_in, veh_mask, rows=False):
        """Cross-attention rounds of T decisions over the candidates of `table`
        (2L (+1) x [H, D/H, C], shared by the T decisions; with `rows`, the same numbers
        as `encode_rows` gives them, 2L (+1) x [C, D]) with dynamic features
        `dyn_in` [T, 7, C] (feature-major) and validity `cust_mask` [T, C]; the depot
        (`depot_in` [T, 3]) and the observed vehicles (`veh_in` [T, K1, 5], `veh_mask`
        [T, K1]) are attended to as well. `self_in` [T, 6].

        Returns (customer compat [T, C], depot compat [T], context [T, D]); the compat
        values are None without a pointer head.
        """
        cfg = self.config
        d, h = cfg.embed_dim, cfg.num_heads
        dh = d // h
        dyn = jnp.where(cust_mask[:, None, :], dyn_in, 0.0)  # [T, 7, C]; empty slots zeroed
        other = other_inputs(depot_in, veh_in, veh_mask)  # [T, 10, 1+K1]
        depot_mask = jnp.ones((veh_mask.shape[0], 1), bool)  # not veh_mask[:, :1]: K1 may be 0
        other_mask = jnp.concatenate([depot_mask, veh_mask], axis=1)
        scale = 1 / math.sqrt(dh)
        if rows:  # 2L (+1) x [C, D] -> [C, H, dh]
            table = [t.reshape(t.shape[0], h, dh) for t in table]
            scores, read = row_scores, row_read
        else:
            scores = functools.partial(head_scores, matmul=self.matmul, dtype=self.dtype)
            read = functools.partial(head_read, matmul=self.matmul, dtype=self.dtype)
        ctx = self.context_embed(self_in)  # [T, D]
        for i in range(cfg.decoder_layers):
            q = self.query_proj[i](self.query_norm[i](ctx))  # [T, D]
            dyn_kv, other_kv = self.dynamic_kv[i], self.other_kv[i]
            cust = scores(table[2 * i], q.reshape(-1, h, dh))
            cust = cust + dyn_kv.scores(dyn, q)  # [T, H, C]
            rest = other_kv.scores(other, q)  # [T, H, 1+K1]
            w_cust, w_rest = two_part_softmax(
                cust * scale, cust_mask[:, None], rest * scale, other_mask[:, None]
            )
            out = read(w_cust, table[2 * i + 1]).reshape(-1, d)
            out = out + dyn_kv.read(dyn, w_cust) + other_kv.read(other, w_rest)
            ctx = ctx + self.attn_out[i](out)
        ctx = ctx + self.ff(self.ff_norm(ctx))
        ctx = self.out_norm(ctx)
        if not self.with_pointer:
            return None, None, ctx
        q = self.pointer_query(ctx)  # [T, D], one head
        ptr_keys = table[2 * cfg.decoder_layers]  # one head of width D
        ptr_keys = ptr_keys.reshape(-1, 1, d) if rows else ptr_keys.reshape(1, d, -1)
        cust = scores(ptr_keys, q[:, None])[:, 0]
        cust = cust + self.pointer_dynamic.scores(dyn, q)[:, 0]  # [T, C]
        depot = self.pointer_other.scores(other[..., :1], q)[:, 0, 0]  # [T]
        return cust / math.sqrt(d), depot / math.sqrt(d), ctx


NUM_OTHER = NUM_DEPOT + NUM_VEHICLE + 2  # + an indicator of each type: its keys' bias


def other_inputs(depot_in: jax.Array, veh_in: jax.Array, veh_mask: jax.Array) -> jax.Array:
    """[T, 10, 1+K1] raw features of the tokens [depot, K1 vehicles]: the depot's 3
    features, a vehicle's 5, then an indicator of the depot and one of a vehicle (the
    bias of their keys and values). Each token fills its own rows and zeros the rest;
    empty vehicle slots are zeroed (their garbage never enters a product)."""
    t, k1 = veh_in.shape[:2]
    veh = jnp.where(veh_mask[:, None, :], jnp.swapaxes(veh_in, 1, 2), 0.0)  # [T, 5, K1]
    zeros, ones = jnp.zeros((t, 1, 1 + k1)), jnp.ones((t, 1, 1))
    depot = jnp.concatenate(
        [depot_in[:, :, None], jnp.zeros((t, NUM_VEHICLE, 1)), ones, zeros[..., :1]], 1
    )
    vehicles = jnp.concatenate(
        [jnp.zeros((t, NUM_DEPOT, k1)), veh, zeros[..., 1:], ones.repeat(k1, 2)], 1
    )
    return jnp.concatenate([depot, vehicles], axis=2)


def two_part_softmax(a, a_mask, b, b_mask):
    """softmax over the concatenation of a [..., n] and b [..., m], masked with
    `finfo.min` where their masks are False, as its two parts (the concatenation is
    never formed)."""
    a, b = masked_fill(a, a_mask), masked_fill(b, b_mask)
    top = jax.lax.stop_gradient(jnp.maximum(jnp.max(a, -1), jnp.max(b, -1)))[..., None]
    ea, eb = jnp.exp(a - top), jnp.exp(b - top)
    total = jnp.sum(ea, -1, keepdims=True) + jnp.sum(eb, -1, keepdims=True)
    return ea / total, eb / total


def block_diagonal(w: jax.Array, heads: int) -> jax.Array:
    """[D, H*F]: head h of `w` [F, D] (its columns h*D/H...) on the diagonal block h, so
    that q @ block_diagonal(w) gives every head's q_h . w_h[f] in one matrix product."""
    f, d = w.shape
    blocks = jnp.einsum(
        "fhd,hg->hdgf", w.reshape(f, heads, d // heads), jnp.eye(heads, dtype=w.dtype)
    )
    return blocks.reshape(d, heads * f)


class LinearTokens(nn.Module):
    """Tokens whose key and value are linear in F raw features: k_i = W_k^T x_i.

    Scores and read-outs are computed on the query side, q_h . k_i,h = (W_k,h q_h) . x_i
    and sum_i w_h,i v_i,h = W_v,h^T (sum_i w_h,i x_i), so no [n, D] array is ever formed
    per decision (it would dominate the cost of a decision and, in the backward pass,
    the copies of its weight gradient). Both head-wise products with the weights are
    one matrix product with a block-diagonal weight. Tokens are feature-major, x [T, F, n]
    for T decisions; a constant feature gives a token type its bias.
    """

    features: int
    dim: int
    heads: int
    matmul: bool = False  # see `head_scores`
    value: bool = True
    dtype: Any = None  # of the matrix products (`matmul`)

    def setup(self):
        init = nn.initializers.lecun_normal()
        self.w_key = self.param("key_kernel", init, (self.features, self.dim))
        if self.value:
            self.w_value = self.param("value_kernel", init, (self.features, self.dim))

    def scores(self, x: jax.Array, q: jax.Array) -> jax.Array:
        """[T, H, n]: per-head q_h . k_i,h for tokens x [T, F, n] and queries q [T, D]."""
        u = matmul(q, block_diagonal(self.w_key, self.heads), self.dtype)
        u = u.reshape(-1, self.heads, self.features)
        if self.matmul:
            return einsum("thf,tfn->thn", u, x, self.dtype)
        out = u[:, :, 0, None] * x[:, None, 0]  # F fused multiply-adds
        for f in range(1, self.features):
            out = out + u[:, :, f, None] * x[:, None, f]
        return out

    def read(self, x: jax.Array, w: jax.Array) -> jax.Array:
        """[T, D]: every head's sum_i w[t, h, i] v_i,h for tokens x [T, F, n] and weights
        w [T, H, n], heads side by side."""
        z = einsum("thn,tfn->thf", w, x, self.dtype).reshape(w.shape[0], -1)  # [T, H*F]
        return matmul(z, block_diagonal(self.w_value, self.heads).T, self.dtype)


def _same_vehicle_slots(a: tuple, b: tuple) -> tuple[tuple, tuple]:
    """Two `_node_inputs` tuples with their vehicle slots (K1) padded to the larger
    count with empty slots (zero features, masked), so they can be stacked."""

    def pad(inputs, k1):
        *head, veh, mask = inputs
        extra = k1 - veh.shape[1]
        veh = jnp.pad(veh, ((0, 0), (0, extra), (0, 0)))
        return (*head, veh, jnp.pad(mask, ((0, 0), (0, extra))))

    k1 = max(a[-1].shape[1], b[-1].shape[1])
    return pad(a, k1), pad(b, k1)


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
        self.value_head = ValueHead(cfg.embed_dim, compute_dtype(cfg.matmul_dtype))

    def __call__(self, obs: Observation) -> tuple[jax.Array, jax.Array]:
        """(logits [1+K2], value []) from the observation alone."""
        s = self.scales
        if self.config.variant == "transformer":
            return self._transformer(obs)
        # Empty slots zeroed before any layer (the dynamic part is zeroed in `decode`):
        # their table columns are weighed by an exact 0, and 0 * NaN would be NaN.
        static = jnp.where(obs.customer_mask[:, None], feats.static_from_observation(obs, s), 0.0)
        dyn = feats.dynamic_from_observation(obs, s)
        tables = {
            "actor": self.actor.encode(static),
            "critic": None if self.critic is None else self.critic.encode(static),
        }
        many = jax.tree.map(lambda x: x[None], obs)
        inputs = (dyn[None], obs.customer_mask[None], *jax.vmap(self._shared_inputs)(many))
        logits, values = self._fast(tables, inputs, many, None)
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
            due=instance.due,
        )

    def decode(self, cache: EpisodeCache | None, obs: Observation) -> tuple[jax.Array, jax.Array]:
        """(logits [1+K2], value []) using the per-episode cache of `encode`. Customers
        outside the observation's slots are masked out before any softmax.

        With fewer slots than customers (K2 < N, a PO view) the cached keys and values
        of the observed slots are gathered and the decision runs over the K2 slots, so
        its cost does not grow with N; with K2 = N it runs over the cache in node order.
        The same numbers either way (the slot features are the node-order ones)."""
        many = jax.tree.map(lambda x: x[None], obs)
        if self.config.variant == "fast" and obs.customer_nodes.shape[0] < self.num_customers:
            logits, values = self._decode_slots(cache, many)
        else:
            logits, values = self.decode_many(cache, many)
        return logits[0], values[0]

    def _decode_slots(self, cache: EpisodeCache, obs: Observation) -> tuple[jax.Array, jax.Array]:
        """`decode_many` of ONE observation [1, ...] over its K2 slots: the cache's
        rows of the observed customers (zeros in empty slots), the dynamic part read
        from the slots (as `__call__` does)."""
        ids = jnp.clip(obs.customer_nodes[0] - 1, 0, self.num_customers - 1)  # [K2]
        filled = obs.customer_mask[0]

        def gather(rows):
            if rows is None:
                return None
            return tuple(jnp.where(filled[:, None], jnp.take(r, ids, axis=0), 0.0) for r in rows)

        tables = {"actor": gather(cache.actor_rows), "critic": gather(cache.critic_rows)}
        dyn = jax.vmap(feats.dynamic_from_observation, in_axes=(0, None))(obs, self.scales)
        inputs = (dyn, obs.customer_mask, *jax.vmap(self._shared_inputs)(obs))
        return self._fast(tables, inputs, obs, None, rows=True)

    def decode_many(
        self, cache: EpisodeCache | None, obs: Observation
    ) -> tuple[jax.Array, jax.Array]:
        """`decode` of T observations [T, ...] of the episode of `cache`: (logits
        [T, 1+K2], values [T])."""
        if self.config.variant == "transformer":
            return jax.vmap(self._transformer)(obs)
        inputs = self._node_inputs(cache, obs)
        tables = {"actor": cache.actor, "critic": cache.critic}
        return self._fast(tables, inputs, obs, obs.customer_nodes)

    def decode_pair(
        self, cache: EpisodeCache | None, obs: Observation, critic_obs: Observation
    ) -> tuple[jax.Array, jax.Array]:
        """(logits [T, 1+K2] of `obs`, values [T] of `critic_obs`): the policy on one view
        and the centralized critic on another (the FO view) of the same T states, in
        one pass. With a shared trunk both views go through it together (the cache is
        the same; a view with fewer vehicle slots is padded with empty ones, which
        weigh exactly 0); `transformer` runs the two views one after the other."""
        if self.config.variant == "transformer":
            return jax.vmap(self._transformer)(obs)[0], jax.vmap(self._transformer)(critic_obs)[1]
        actor_in = self._node_inputs(cache, obs)
        critic_in = self._node_inputs(cache, critic_obs)
        if self.critic is not None:
            cust, depot, _ = self.actor.decode(cache.actor, *actor_in)
            _, _, ctx = self.critic.decode(cache.critic, *critic_in)
        else:  # one trunk pass over both views; the critic rows' pointer goes unused
            actor_in, critic_in = _same_vehicle_slots(actor_in, critic_in)
            both = jax.tree.map(lambda a, c: jnp.concatenate([a, c]), actor_in, critic_in)
            cust, depot, ctx = self.actor.decode(cache.actor, *both)
            t = obs.action_mask.shape[0]
            cust, depot, ctx = cust[:t], depot[:t], ctx[t:]
        logits = self._logits(cust, depot, obs, obs.customer_nodes)
        return logits, jax.vmap(self.value_head)(ctx)

    def _node_inputs(self, cache: EpisodeCache, obs: Observation) -> tuple[jax.Array, ...]:
        """The inputs of `FastTrunk.decode` for T observations [T, ...], candidates in
        node order: (dyn [T, 7, N], customer mask [T, N], self [T, 6], depot [T, 3],
        vehicles [T, K1, 5], vehicle mask [T, K1])."""
        s = self.scales

        def one(o):
            dyn = feats.dynamic_in_node_order(cache.customer_xy, cache.ready, cache.due, o, s)
            return dyn, feats.node_mask(o, self.num_customers), *self._shared_inputs(o)

        return jax.vmap(one)(obs)

    def _shared_inputs(self, obs):
        """(self [6], depot [3], vehicles [K1, 5], vehicle mask [K1]) of both variants."""
        s = self.scales
        vehicles = feats.vehicle_inputs(obs, s)
        return feats.self_inputs(obs, s), feats.depot_inputs(obs, s), vehicles, obs.vehicle_mask

    def _fast(self, tables, inputs, obs, slot_nodes, rows=False):
        """T decisions: `inputs` as from `_node_inputs` (or in slot order), obs [T, ...],
        slot_nodes [T, K2] (the node behind each slot, when the candidates are in node
        order) or None; `rows`: the tables are cache rows (`FastTrunk.decode`)."""
        cust, depot, ctx = self.actor.decode(tables["actor"], *inputs, rows=rows)
        if self.critic is not None:
            _, _, ctx = self.critic.decode(tables["critic"], *inputs, rows=rows)
        return self._logits(cust, depot, obs, slot_nodes), jax.vmap(self.value_head)(ctx)

    def _logits(self, cust, depot, obs, slot_nodes):
        """[T, 1+K2] pointer logits from customer compat [T, C] and depot compat [T]."""
        if slot_nodes is not None:  # node order -> slot order
            cust = jnp.take_along_axis(cust, jnp.clip(slot_nodes - 1, 0, cust.shape[1] - 1), 1)
        compat = jnp.concatenate([depot[:, None], cust], axis=1)
        return pointer_logits(compat, obs.action_mask, self.config.clip)

    def _transformer(self, obs):
        customers = feats.customer_inputs(obs, self.scales)
        inputs = (*self._shared_inputs(obs), customers, obs.customer_mask)
        compat, ctx = self.actor(*inputs)
        if self.critic is not None:
            _, ctx = self.critic(*inputs)
        logits = pointer_logits(compat, obs.action_mask, self.config.clip)
        return logits, self.value_head(ctx)
