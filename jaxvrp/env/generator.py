"""Random instances from the paper's Tables I and II (the distributions: the environment
page of the docs)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.types import Instance


def sample_speeds(config: EnvConfig, key: jax.Array) -> jax.Array:
    """[M, N+1] float32 speeds, one per (vehicle m, destination node n) pair:
    N(V f_m, speed_std^2) clipped below at `min_speed_ratio` V (f_m the fleet's factors,
    all 1 for a homogeneous fleet). Consumes `key`; `generate_instance` draws its speeds
    with it, and `jaxvrp.resample_unknown` redraws the legs not yet driven."""
    m, n, v = config.num_vehicles, config.num_customers, config.mean_speed
    factors = jnp.asarray(config.fleet_factors, jnp.float32)[:, None]
    noise = jax.random.normal(key, (m, n + 1))
    speed = jnp.maximum(v * factors + config.speed_std * noise, config.min_speed_ratio * v)
    return speed.astype(jnp.float32)


def generate_instance(config: EnvConfig, key: jax.Array) -> Instance:
    """Samples one instance. Consumes `key`.

    Integer quantities (coordinates, service times, ready times, widths, reveal times)
    are discrete uniforms on integer ranges, stored as float32. Speeds are sampled once
    for every (vehicle, destination node) pair, so `step` needs no randomness. With
    `num_customers_range` / `num_vehicles_range` the instance's own sizes n, m are drawn
    too (discrete uniforms; the rows beyond them are padding, drawn like the rest and
    never read), with `fleet_ratio_range` m = round(r n) for a uniform r; without, the
    sizes are left None (the whole buffers).
    """
    n, m, h, v = config.num_customers, config.num_vehicles, config.horizon, config.mean_speed
    keys = jax.random.split(key, 10)
    # Sizes from keys of their own, so a fixed-size config draws what it always drew.
    size_keys = jax.random.split(jax.random.fold_in(key, 1), 2)
    sizes = {}
    for (name, r), k in zip(
        (
            ("num_customers", config.num_customers_range),
            ("num_vehicles", config.num_vehicles_range),
        ),
        size_keys,
        strict=True,
    ):
        if r is not None:
            sizes[name] = jax.random.randint(k, (), r[0], r[1] + 1).astype(jnp.int32)
    if config.fleet_ratio_range is not None:
        lo, hi = config.fleet_ratio_range
        ratio = jax.random.uniform(jax.random.fold_in(key, 2), (), jnp.float32, lo, hi)
        own_n = sizes.get("num_customers", n)
        fleet = jnp.round(ratio * own_n).astype(jnp.int32)
        sizes["num_vehicles"] = jnp.clip(fleet, 1, m)
    grid = config.grid_size
    depot_xy = jax.random.randint(keys[0], (2,), 0, grid + 1).astype(jnp.float32)
    customer_xy = jax.random.randint(keys[1], (n, 2), 0, grid + 1).astype(jnp.float32)

    p_tw = jax.random.choice(keys[2], jnp.asarray(config.p_tw_choices, jnp.float32))
    has_tw = jax.random.bernoulli(keys[3], p_tw, (n,))
    s_lo, s_hi = config.service_range
    service = jax.random.randint(keys[4], (n,), s_lo, s_hi + 1).astype(jnp.float32)

    depot_dist = jnp.linalg.norm(customer_xy - depot_xy, axis=-1)
    t_max = h - depot_dist / v - service
    ready_hi = jnp.floor(jnp.maximum(t_max, 0.0)).astype(jnp.int32)
    ready_tw = jax.random.randint(keys[5], (n,), 0, ready_hi + 1).astype(jnp.float32)
    w_lo, w_hi = config.window_range
    width = jax.random.randint(keys[6], (n,), w_lo, w_hi + 1).astype(jnp.float32)
    ready = jnp.where(has_tw, ready_tw, 0.0)
    due = jnp.where(has_tw, jnp.minimum(ready_tw + width, h), h)

    speed = sample_speeds(config, keys[7])

    is_dynamic = jax.random.bernoulli(keys[8], config.dynamic_ratio, (n,))
    reveal_hi = jnp.where(has_tw, jnp.floor(ready), jnp.floor(h / 2)).astype(jnp.int32)
    reveal_dyn = jax.random.randint(keys[9], (n,), 0, reveal_hi + 1).astype(jnp.float32)
    reveal = jnp.where(is_dynamic, reveal_dyn, 0.0)

    return Instance(
        depot_xy=depot_xy,
        customer_xy=customer_xy,
        ready=ready,
        due=due,
        service=service,
        has_tw=has_tw,
        price=jnp.full((n,), config.price, jnp.float32),
        reveal=reveal,
        speed=speed.astype(jnp.float32),
        **sizes,
    )
