"""The `transformer` variant's trunk: masked self-attention over the observed token set
[self, depot, K1 vehicles, K2 customers] at every decision (masked k-NN attention), and
a pointer head over [depot, customer slots]."""

from __future__ import annotations

import math

import flax.linen as nn
import jax.numpy as jnp

from jaxvrp.policy.config import ModelConfig
from jaxvrp.policy.layers import (
    Dense,
    FeedForward,
    MaskedSelfAttention,
    compute_dtype,
    matmul,
)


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
