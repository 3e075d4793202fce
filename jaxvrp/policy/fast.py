"""The `fast` variant's trunk: every customer embedded on its own (no mixing across
customers) from its static features, once per episode (`FastTrunk.encode`); each
decision (`FastTrunk.decode`) runs rounds of masked cross-attention from the acting
vehicle's query over the depot, the observed vehicles and the candidate customers,
then the pointer head.

A customer's dynamic features (relative position, times to its window) enter keys and
values linearly, so they are applied on the query side: the score of customer j is
q . K_j + (W_d^T q) . d_j and the read-out adds W_v^T sum_j w_j d_j, which never forms a
[C, D] array per decision (`LinearTokens`). The candidates come either as the
per-episode tables in node order, shared by every decision of the episode (the FO
pass, `jaxvrp.policy.nodes`), or as rows gathered per decision for its observed slots
(the PO pass, `jaxvrp.policy.slots`).
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxvrp.policy.config import ModelConfig
from jaxvrp.policy.features import NUM_DEPOT, NUM_DYNAMIC, NUM_VEHICLE, NodeDynamic
from jaxvrp.policy.layers import Dense, FeedForward, compute_dtype, einsum, masked_fill, matmul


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


def row_scores(keys: jax.Array, q: jax.Array, matmul: bool = False, dtype=None) -> jax.Array:
    """[T, H, C]: `head_scores` for keys one row per candidate and decision,
    [T, C, H, dh] (the layout of gathered cache rows; a leading 1 shares them).

    `matmul=False`: dh fused multiply-adds, with no transpose of the keys (a `jnp.sum`
    over dh is 14x slower on XLA:CPU under vmap), the fastest form for the rollout's
    single decision; `matmul=True`: an `einsum`, whose backward pass in the training
    pass over many decisions is far cheaper than the unrolled form's (a stage-2
    gradient at N = 50: 233 -> 129 us per decision on a 2-core CPU).
    """
    if matmul:
        keys = jnp.broadcast_to(keys, (q.shape[0], *keys.shape[1:]))
        return einsum("tchd,thd->thc", keys, q, dtype)
    out = keys[:, :, :, 0] * q[:, None, :, 0]  # dh fused multiply-adds, [T, C, H]
    for j in range(1, keys.shape[3]):
        out = out + keys[:, :, :, j] * q[:, None, :, j]
    return jnp.swapaxes(out, 1, 2)


UNROLL_CANDIDATES = 64  # `row_read` unrolls up to this many candidates


def row_read(w: jax.Array, values: jax.Array, matmul: bool = False, dtype=None) -> jax.Array:
    """[T, H, dh]: `head_read` for values one row per candidate and decision,
    [T, C, H, dh]. `matmul=False`: C fused multiply-adds (on XLA:CPU at C = 20 under
    vmap 5x faster than the batched matrix product and 60x than a `jnp.sum` over C), a
    matrix product above `UNROLL_CANDIDATES`; `matmul=True`: an `einsum` (see
    `row_scores`)."""
    if matmul or values.shape[1] > UNROLL_CANDIDATES:
        values = jnp.broadcast_to(values, (w.shape[0], *values.shape[1:]))
        return einsum("thc,tchd->thd", w, values, dtype)
    out = w[:, :, 0, None] * values[:, 0]
    for c in range(1, values.shape[1]):
        out = out + w[:, :, c, None] * values[:, c]
    return out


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

    def decode(
        self,
        table,
        dyn_in,
        cust_mask,
        self_in,
        depot_in,
        veh_in,
        veh_mask,
        rows=False,
        pointer=True,
    ):
        """Cross-attention rounds of T decisions over the candidates of `table`
        (2L (+1) x [H, D/H, C], shared by the T decisions; with `rows`, the numbers of
        `encode_rows` gathered for each decision's own candidates, 2L (+1) x [T, C, D])
        with dynamic features `dyn_in` [T, 7, C] (feature-major) and validity
        `cust_mask` [T, C]; the depot (`depot_in` [T, 3]) and the observed vehicles
        (`veh_in` [T, K1, 5], `veh_mask` [T, K1]) are attended to as well. `self_in`
        [T, 6].

        Returns (customer compat [T, C], depot compat [T], context [T, D]); the compat
        values are None without a pointer head or with `pointer=False` (a value only).
        """
        cfg = self.config
        d, h = cfg.embed_dim, cfg.num_heads
        dh = d // h
        dyn = dyn_in  # [T, 7, C], or its linear parts over the candidates in node order
        if not isinstance(dyn, NodeDynamic):  # empty slots zeroed
            dyn = jnp.where(cust_mask[:, None, :], dyn, 0.0)
        other = other_inputs(depot_in, veh_in, veh_mask)  # tokens [depot, K1 vehicles]
        depot_mask = jnp.ones((veh_mask.shape[0], 1), bool)  # not veh_mask[:, :1]: K1 may be 0
        other_mask = jnp.concatenate([depot_mask, veh_mask], axis=1)
        scale = 1 / math.sqrt(dh)
        if rows:  # 2L (+1) x [T, C, D] -> [T, C, H, dh]
            table = [t.reshape(*t.shape[:2], h, dh) for t in table]
            scores = functools.partial(row_scores, matmul=self.matmul, dtype=self.dtype)
            read = functools.partial(row_read, matmul=self.matmul, dtype=self.dtype)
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
            # The read-outs are linear in the weights: they take the softmax's numerators
            # and the sum is divided by its denominator after ([T, H, dh], not [T, H, C]:
            # the backward pass then has no reduction over the candidates).
            e_cust, e_rest, total = two_part_exp(
                cust * scale, cust_mask[:, None], rest * scale, other_mask[:, None]
            )
            out = read(e_cust, table[2 * i + 1]).reshape(-1, d)
            out = out + dyn_kv.read(dyn, e_cust) + other_kv.read(other, e_rest)
            out = (out.reshape(-1, h, dh) / total).reshape(-1, d)
            ctx = ctx + self.attn_out[i](out)
        ctx = ctx + self.ff(self.ff_norm(ctx))
        ctx = self.out_norm(ctx)
        if not (self.with_pointer and pointer):
            return None, None, ctx
        q = self.pointer_query(ctx)  # [T, D], one head
        ptr_keys = table[2 * cfg.decoder_layers]  # one head of width D
        if rows:
            ptr_keys = ptr_keys.reshape(*ptr_keys.shape[:2], 1, d)
        else:
            ptr_keys = ptr_keys.reshape(1, d, -1)
        cust = scores(ptr_keys, q[:, None])[:, 0]
        cust = cust + self.pointer_dynamic.scores(dyn, q)[:, 0]  # [T, C]
        depot_only = other._replace(vehicles=other.vehicles[..., :0])
        depot = self.pointer_other.scores(depot_only, q)[:, 0, 0]  # [T]
        return cust / math.sqrt(d), depot / math.sqrt(d), ctx


NUM_OTHER = NUM_DEPOT + NUM_VEHICLE + 2  # + an indicator of each type: its keys' bias


class OtherTokens(NamedTuple):
    """The tokens [depot, K1 vehicles] of T decisions, feature-major, as their nonzero
    features only: 10 raw features per token (the depot's 3, a vehicle's 5, then an
    indicator of the depot and one of a vehicle: the bias of their keys and values), of
    which a depot fills rows `DEPOT_ROWS` and a vehicle `VEHICLE_ROWS` (`LinearTokens`
    reads them so, never forming the [T, 10, 1+K1] array of mostly zeros)."""

    depot: jax.Array  # [T, 4]: the depot's 3 features and its indicator (1)
    vehicles: jax.Array  # [T, 6, K1]: each vehicle's 5 features and 1 (0 in empty slots)


DEPOT_ROWS = (0, 1, 2, 8)
VEHICLE_ROWS = (3, 4, 5, 6, 7, 9)


def other_inputs(depot_in: jax.Array, veh_in: jax.Array, veh_mask: jax.Array) -> OtherTokens:
    """The tokens [depot, K1 vehicles] from the depot's features [T, 3] and the observed
    vehicles' [T, K1, 5] with their mask [T, K1]; empty vehicle slots are zeroed (their
    garbage never enters a product)."""
    t = veh_in.shape[0]
    veh = jnp.swapaxes(veh_in, 1, 2)  # [T, 5, K1]
    veh = jnp.concatenate([veh, jnp.ones_like(veh[:, :1])], axis=1)
    depot = jnp.concatenate([depot_in, jnp.ones((t, 1), depot_in.dtype)], axis=1)
    return OtherTokens(depot, jnp.where(veh_mask[:, None, :], veh, 0.0))


def two_part_exp(a, a_mask, b, b_mask):
    """(e_a, e_b, total): the softmax over the concatenation of a [..., n] and b [..., m]
    (masked with `finfo.min` where their masks are False) as its numerators in two parts
    and their sum [..., 1], softmax = (e_a, e_b) / total (the concatenation is never
    formed)."""
    a, b = masked_fill(a, a_mask), masked_fill(b, b_mask)
    top = jax.lax.stop_gradient(jnp.maximum(jnp.max(a, -1), jnp.max(b, -1)))[..., None]
    ea, eb = jnp.exp(a - top), jnp.exp(b - top)
    return ea, eb, jnp.sum(ea, -1, keepdims=True) + jnp.sum(eb, -1, keepdims=True)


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

    def scores(self, x, q: jax.Array) -> jax.Array:
        """[T, H, n]: per-head q_h . k_i,h for tokens x [T, F, n] (or the same tokens held
        as `NodeDynamic` or `OtherTokens`) and queries q [T, D]."""
        u = matmul(q, block_diagonal(self.w_key, self.heads), self.dtype)
        u = u.reshape(-1, self.heads, self.features)  # [T, H, F]
        if isinstance(x, NodeDynamic):
            return self._scores_of_parts(x, u)
        if isinstance(x, OtherTokens):
            u_d = jnp.concatenate([u[..., :3], u[..., 8:9]], -1)  # `DEPOT_ROWS`
            u_v = jnp.concatenate([u[..., 3:8], u[..., 9:]], -1)  # `VEHICLE_ROWS`
            depot = jnp.sum(u_d * x.depot[:, None, :], -1, keepdims=True)
            return jnp.concatenate([depot, self._contract(u_v, x.vehicles)], -1)
        return self._contract(u, x)

    def read(self, x, w: jax.Array) -> jax.Array:
        """[T, D]: every head's sum_i w[t, h, i] v_i,h for tokens x [T, F, n] (or the same
        tokens held as `NodeDynamic` or `OtherTokens`) and weights w [T, H, n], heads side
        by side."""
        if isinstance(x, NodeDynamic):
            z = self._read_of_parts(x, w)
        elif isinstance(x, OtherTokens):  # rows 0-2, 3-7, 8, 9 (`DEPOT_ROWS`, `VEHICLE_ROWS`)
            z_d = w[..., :1] * x.depot[:, None, :]  # [T, H, 4]
            z_v = einsum("thk,tfk->thf", w[..., 1:], x.vehicles, self.dtype)  # [T, H, 6]
            z = jnp.concatenate([z_d[..., :3], z_v[..., :5], z_d[..., 3:], z_v[..., 5:]], -1)
        else:
            z = einsum("thn,tfn->thf", w, x, self.dtype)  # [T, H, F]
        z = z.reshape(w.shape[0], -1)  # [T, H*F]
        return matmul(z, block_diagonal(self.w_value, self.heads).T, self.dtype)

    def _contract(self, u: jax.Array, x: jax.Array) -> jax.Array:
        """[T, H, n]: sum_f u[t, h, f] x[t, f, n]."""
        if self.matmul:
            return einsum("thf,tfn->thn", u, x, self.dtype)
        out = u[:, :, 0, None] * x[:, None, 0]  # F fused multiply-adds
        for f in range(1, x.shape[1]):
            out = out + u[:, :, f, None] * x[:, None, f]
        return out

    def _scores_of_parts(self, x: NodeDynamic, u: jax.Array) -> jax.Array:
        """u . (P_f fixed + P_e ego + P_v varying) (`NodeDynamic`). The episode's part and
        the decision's constant (on `fixed`'s row of ones) are one matrix product
        [T H, 5] x [5, n] shared by the decisions (its gradient one more: no reduction
        over the candidates), the varying part a contraction over its 2 features."""
        p_f, p_e, p_v = x.maps
        u_f, u_e, u_v = (jnp.einsum("thf,fp->thp", u, p) for p in (p_f, p_e, p_v))
        const = jnp.einsum("the,te->th", u_e, x.ego)[..., None]  # [T, H, 1]
        u_f = jnp.concatenate([u_f, const], axis=-1)  # [T, H, 5]
        if self.matmul:
            out = einsum("thp,pn->thn", u_f, x.fixed, self.dtype)
        else:
            out = self._contract(u_f, x.fixed[None])
        return out + self._contract(u_v, x.varying)

    def _read_of_parts(self, x: NodeDynamic, w: jax.Array) -> jax.Array:
        """[T, H, F]: sum_n w[t, h, n] x[t, :, n] from the parts (`_scores_of_parts`);
        the weights' sum (times the decision's part) from `fixed`'s row of ones."""
        p_f, p_e, p_v = x.maps
        if self.matmul:
            s_f = einsum("thn,pn->thp", w, x.fixed, self.dtype)  # [T, H, 5]
        else:
            s_f = einsum("thn,tpn->thp", w, x.fixed[None], self.dtype)
        s_v = einsum("thn,tvn->thv", w, x.varying, self.dtype)
        ego = s_f[..., 4:] * x.ego[:, None, :]  # [T, H, 3]
        parts = ((s_f[..., :4], p_f), (ego, p_e), (s_v, p_v))
        return sum(jnp.einsum("thp,fp->thf", a, p) for a, p in parts)
