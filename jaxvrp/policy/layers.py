"""Building blocks shared by both network variants (Flax Linen): masked logits, matrix
products in a chosen dtype, dense and feed-forward layers, the value head and masked
self-attention."""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp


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
