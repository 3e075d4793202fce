"""Network inputs: observation features scaled to O(1), split the way each variant uses them.

Every input is read from the acting vehicle's observation (the environment page of the
docs), so nothing unobserved can reach a policy through here. Lengths are divided by
`grid_size`, times by `horizon`, prices by `price` (when positive). Two derived customer
features help a linear read-out see time-window feasibility: the slack
`due - t - dist / V` and the wait `max(ready - t - dist / V, 0)`, with V the mean speed.

For the `fast` variant a customer's features are split into a static part, fixed for
the whole episode and independent of the acting vehicle (service, window flag, price,
position relative to the depot), and a dynamic part relative to the acting vehicle and
to now. The static part can then be embedded once per episode from the instance
(`static_from_instance`) and gives the same numbers as when it is rebuilt from an
observation (`static_from_observation`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.observation import squared_norm
from jaxvrp.env.types import Instance, Observation

NUM_SELF = 6  # (x, y, t) of the vehicle, (dx, dy, dist) of the depot
NUM_DEPOT = 3
NUM_VEHICLE = 5
NUM_STATIC = 6  # service, has_tw, price, (dx, dy, dist) from the depot
NUM_DYNAMIC = 7  # dx, dy, dist, ready - t, due - t, slack, wait
NUM_CUSTOMER = NUM_STATIC + NUM_DYNAMIC


class Scales(NamedTuple):
    """Static divisors of the features (Python floats, from `EnvConfig`)."""

    length: float  # km
    time: float  # minutes
    price: float
    speed: float  # km/min

    @classmethod
    def of(cls, config: EnvConfig) -> Scales:
        price = config.price if config.price > 0 else 1.0
        return cls(float(config.grid_size), float(config.horizon), price, config.mean_speed)


def self_inputs(obs: Observation, s: Scales) -> jax.Array:
    """[6]: the acting vehicle's (x, y, t) and the depot's (dx, dy, dist)."""
    x, y, t = obs.self_features[0], obs.self_features[1], obs.self_features[2]
    d = obs.depot_features
    return jnp.stack([x / s.length, y / s.length, t / s.time, *(d / s.length)])


def depot_inputs(obs: Observation, s: Scales) -> jax.Array:
    """[3]: the depot's (dx, dy, dist) from the acting vehicle."""
    return obs.depot_features / s.length


def vehicle_inputs(obs: Observation, s: Scales) -> jax.Array:
    """[K1, 5]: observed vehicles' (dx, dy, dist, avail - t, done), scaled."""
    f = obs.vehicle_features
    scale = jnp.array([s.length, s.length, s.length, s.time, 1.0], f.dtype)
    return f / scale


def shared_inputs(obs: Observation, s: Scales) -> tuple[jax.Array, ...]:
    """(self [6], depot [3], vehicles [K1, 5], vehicle mask [K1]): the inputs of both
    variants besides the customers."""
    return self_inputs(obs, s), depot_inputs(obs, s), vehicle_inputs(obs, s), obs.vehicle_mask


def _dynamic(dx, dy, dist, ready_rel, due_rel, s: Scales) -> jax.Array:
    travel = dist / s.speed
    slack = due_rel - travel
    wait = jnp.maximum(ready_rel - travel, 0.0)
    cols = [dx / s.length, dy / s.length, dist / s.length]
    cols += [ready_rel / s.time, due_rel / s.time, slack / s.time, wait / s.time]
    return jnp.stack(cols)  # feature-major [7, C]: the layout the attention reads


def _static(service, has_tw, price, rx, ry, s: Scales) -> jax.Array:
    rdist = jnp.sqrt(rx * rx + ry * ry)
    cols = [service / s.time, has_tw, price / s.price]
    cols += [rx / s.length, ry / s.length, rdist / s.length]
    return jnp.stack(cols, axis=-1)


def static_from_observation(obs: Observation, s: Scales) -> jax.Array:
    """[K2, 6]: the static part of each observed customer slot, rebuilt from the slot's
    relative features (position relative to the depot = (dx, dy) - depot (dx, dy))."""
    f = obs.customer_features
    rx = f[:, 0] - obs.depot_features[0]
    ry = f[:, 1] - obs.depot_features[1]
    return _static(f[:, 5], f[:, 6], f[:, 7], rx, ry, s)


def dynamic_from_observation(obs: Observation, s: Scales) -> jax.Array:
    """[7, K2] (feature-major): the dynamic part of each observed customer slot."""
    f = obs.customer_features
    return _dynamic(f[:, 0], f[:, 1], f[:, 2], f[:, 3], f[:, 4], s)


def customer_inputs(obs: Observation, s: Scales) -> jax.Array:
    """[K2, 13]: static and dynamic parts of each customer slot side by side."""
    dyn = dynamic_from_observation(obs, s).T
    return jnp.concatenate([static_from_observation(obs, s), dyn], axis=1)


def static_from_instance(instance: Instance, s: Scales) -> jax.Array:
    """[N, 6]: the static part of every customer, in node order (node j at row j-1)."""
    rel = instance.customer_xy - instance.depot_xy
    has_tw = instance.has_tw.astype(jnp.float32)
    return _static(instance.service, has_tw, instance.price, rel[:, 0], rel[:, 1], s)


class NodeDynamic(NamedTuple):
    """The dynamic features [T, 7, N] of every customer in node order for T decisions of
    one episode, held as their linear parts: x = P_f @ fixed + (P_e @ ego)[:, :, None]
    + P_v @ varying, with (P_f, P_e, P_v) = `maps`.

    Five of the seven features are a per-customer number of the episode minus one of the
    decision (dx = x_c - x_v, ready - t, ...), so a layer linear in them
    (`jaxvrp.policy.fast.LinearTokens`) reads the episode's `fixed` [5, N] with one
    matrix product shared by the T decisions, and only the distance and the wait vary
    per decision and customer: 2 numbers per customer instead of 7.
    """

    # [5, N]: x / L, y / L, ready / T, due / T, 1 (a row of ones; 0 for padding customers)
    fixed: jax.Array
    ego: jax.Array  # [T, 3]: the acting vehicle's x / L, y / L, t / T
    varying: jax.Array  # [T, 2, N]: dist / L, wait / T
    maps: tuple[jax.Array, jax.Array, jax.Array]  # [7, 4], [7, 3], [7, 2] constants


def dynamic_maps(s: Scales) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(P_f [7, 4], P_e [7, 3], P_v [7, 2]): the `_dynamic` features (dx, dy, dist,
    ready - t, due - t, slack, wait) as linear maps of `NodeDynamic`'s parts (P_f of the
    first four rows of `fixed`); slack / T = due / T - t / T - (dist / L) L / (V T)."""
    kappa = s.length / (s.speed * s.time)
    fixed = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1],
             [0, 0, 0, 1], [0, 0, 0, 0]]  # fmt: skip
    ego = [[-1, 0, 0], [0, -1, 0], [0, 0, 0], [0, 0, -1], [0, 0, -1], [0, 0, -1], [0, 0, 0]]
    varying = [[0, 0], [0, 0], [1, 0], [0, 0], [0, 0], [-kappa, 0], [0, 1]]
    return tuple(jnp.asarray(m, jnp.float32) for m in (fixed, ego, varying))


def node_fixed(
    customer_xy: jax.Array, ready: jax.Array, due: jax.Array, present: jax.Array, s: Scales
) -> jax.Array:
    """[5, N]: `NodeDynamic.fixed` from the instance's `customer_xy` [N, 2], `ready`,
    `due` [N], zeros where `present` [N] is False (what padding rows hold is never
    read)."""
    cols = [customer_xy[:, 0] / s.length, customer_xy[:, 1] / s.length]
    cols += [ready / s.time, due / s.time, jnp.ones_like(ready)]
    return jnp.where(present, jnp.stack(cols), 0.0)


def node_ego(obs: Observation, s: Scales) -> jax.Array:
    """[3]: `NodeDynamic.ego` of one observation (the acting vehicle's x, y, t)."""
    f = obs.self_features
    return jnp.stack([f[0] / s.length, f[1] / s.length, f[2] / s.time])


def node_varying(customer_xy: jax.Array, ready: jax.Array, obs: Observation, s: Scales):
    """[2, N]: `NodeDynamic.varying` of one observation: each customer's distance from
    the acting vehicle and its wait max(ready - t - dist / V, 0), scaled."""
    t = obs.self_features[2]
    dist = jnp.sqrt(squared_norm(customer_xy - obs.self_features[:2]))
    wait = jnp.maximum(ready - t - dist / s.speed, 0.0)
    return jnp.stack([dist / s.length, wait / s.time])
