"""Per-instance problem sizes inside static buffers.

An `Instance` may hold fewer customers n <= N and fewer vehicles m <= M than its arrays:
`Instance.num_customers` = n and `Instance.num_vehicles` = m (int32 scalars; None means
the whole buffer). Customers n+1..N and vehicles m..M-1 are padding:

- a padding customer has status `ABSENT` from `init` on: it is never revealed, observed
  or chosen (naming it is an invalid action, run as the depot), never expires and never
  counts in the reward;
- a padding vehicle is done from t = 0: it never acts and is never observed;
- k is bounded by the instance: the state's k1 <= m - 1 and k2 <= n (clamped).

Whatever the padding rows hold is never read, so a padded instance plays exactly like the
same instance unpadded. `pad_instance` embeds an instance into larger buffers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxvrp.env.types import Instance


def instance_sizes(instance: Instance) -> tuple[jax.Array, jax.Array]:
    """(n, m) int32 scalars (or [B] for a batch) of an instance, the buffers' sizes where
    the instance leaves them None."""
    n_buf, m_buf = instance.customer_xy.shape[-2], instance.speed.shape[-2]
    batch = instance.customer_xy.shape[:-2]

    def size(value, full):
        if value is None:
            return jnp.full(batch, full, jnp.int32)
        return jnp.asarray(value).astype(jnp.int32)

    return size(instance.num_customers, n_buf), size(instance.num_vehicles, m_buf)


def pad_instance(
    instance: Instance, num_customers: int, num_vehicles: int, fill: float = 0.0
) -> Instance:
    """`instance` (one, unbatched, with n customers and m vehicles in its arrays) inside
    buffers of `num_customers` N >= n and `num_vehicles` M >= m: the padding rows hold
    `fill` (never read), and the sizes n, m are recorded in the instance. A padded
    instance plays exactly like the original. Raises `ValueError` if a buffer is smaller
    than the instance or the instance already carries sizes smaller than its arrays
    (under `jit` / `vmap`, where traced sizes cannot be checked, they are kept as given)."""
    n, m = instance.customer_xy.shape[0], instance.speed.shape[0]
    for name, own, buf in (("num_customers", n, num_customers), ("num_vehicles", m, num_vehicles)):
        if not isinstance(buf, int) or isinstance(buf, bool) or buf < own:
            raise ValueError(
                f"pad_instance: {name} must be an int >= {own} (the instance's); got {buf!r}"
            )
        held = getattr(instance, name)
        if held is not None and not isinstance(held, jax.core.Tracer) and int(held) != own:
            raise ValueError(
                f"pad_instance: the instance is already padded ({name} = {int(held)} in "
                f"buffers of {own}); pad the unpadded instance"
            )
    dn, dm = num_customers - n, num_vehicles - m
    # Sizes it already holds stay (traced under vmap / jit, where they cannot be checked).
    own_n = n if instance.num_customers is None else instance.num_customers
    own_m = m if instance.num_vehicles is None else instance.num_vehicles

    def rows(x, extra, value):
        x = jnp.asarray(x)
        pad = [(0, extra)] + [(0, 0)] * (x.ndim - 1)
        return jnp.pad(x, pad, constant_values=value)

    speed = jnp.asarray(instance.speed, jnp.float32)
    speed = jnp.pad(speed, ((0, dm), (0, dn)), constant_values=1.0 if fill == 0 else fill)
    return Instance(
        depot_xy=jnp.asarray(instance.depot_xy, jnp.float32),
        customer_xy=rows(jnp.asarray(instance.customer_xy, jnp.float32), dn, fill),
        ready=rows(jnp.asarray(instance.ready, jnp.float32), dn, fill),
        due=rows(jnp.asarray(instance.due, jnp.float32), dn, fill),
        service=rows(jnp.asarray(instance.service, jnp.float32), dn, fill),
        has_tw=rows(jnp.asarray(instance.has_tw) != 0, dn, False),
        price=rows(jnp.asarray(instance.price, jnp.float32), dn, fill),
        reveal=rows(jnp.asarray(instance.reveal, jnp.float32), dn, fill),
        speed=speed,
        num_customers=jnp.asarray(own_n, jnp.int32),
        num_vehicles=jnp.asarray(own_m, jnp.int32),
    )


def present_customers(instance: Instance) -> jax.Array:
    """[N] bool: customer row j-1 (node j) belongs to the instance (j <= n)."""
    n_buf = instance.customer_xy.shape[0]
    if instance.num_customers is None:
        return jnp.ones((n_buf,), bool)
    return jnp.arange(n_buf) < instance.num_customers


def present_vehicles(instance: Instance) -> jax.Array:
    """[M] bool: vehicle m belongs to the instance (m < num_vehicles)."""
    m_buf = instance.speed.shape[0]
    if instance.num_vehicles is None:
        return jnp.ones((m_buf,), bool)
    return jnp.arange(m_buf) < instance.num_vehicles


def check_sizes(instance: Instance) -> None:
    """Raises `ValueError` unless concrete sizes lie in [1, N] and [1, M] (traced sizes
    are clipped by `init`)."""
    n_buf, m_buf = instance.customer_xy.shape[0], instance.speed.shape[0]
    for name, full in (("num_customers", n_buf), ("num_vehicles", m_buf)):
        value = getattr(instance, name)
        if value is None or isinstance(value, jax.core.Tracer):
            continue
        if np.ndim(value) != 0:
            raise ValueError(
                f"instance.{name} must be a scalar (a single instance; vmap init for "
                f"batches); got shape {np.shape(value)}"
            )
        v = np.asarray(value)
        if not np.issubdtype(v.dtype, np.integer) or not 1 <= int(v) <= full:
            raise ValueError(
                f"instance.{name} must be an integer in [1, {full}] (the buffer); got {value!r}"
            )
