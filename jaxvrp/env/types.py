"""Pytrees of the environment: instance, state, observation, timestep.

Shapes use N customers, M vehicles, K1 / K2 the static neighbour-buffer sizes of the
view (`EnvConfig.K1`, `EnvConfig.K2` for the default view). Distances are km, times
minutes, speeds km/min. All types are single-instance; a batch adds a leading axis.
"""

from __future__ import annotations

from typing import Any

import jax
from flax import struct


@struct.dataclass
class Instance:
    """One routing problem: everything sampled by `VRPTW.generate`."""

    depot_xy: jax.Array  # [2] float32, km
    customer_xy: jax.Array  # [N, 2] float32, km
    ready: jax.Array  # [N] float32, minutes: earliest service start t_r
    due: jax.Array  # [N] float32, minutes: latest arrival t_d
    service: jax.Array  # [N] float32, minutes: service duration tau
    has_tw: jax.Array  # [N] bool: the customer has a real time window
    price: jax.Array  # [N] float32: reward r_j of an on-time visit
    reveal: jax.Array  # [N] float32, minutes: reveal time a_j (0 = known at the start)
    speed: jax.Array  # [M, N+1] float32, km/min: speed of vehicle m towards node n
    # Per-instance sizes inside the static buffers (`jaxvrp.env.padding`):
    # customers 1..n and vehicles 0..m-1 take part; the rest are padding, absent from the
    # episode (their data is never read). None means the whole buffer (n = N, m = M).
    num_customers: jax.Array | None = None  # [] int32: n, 1 <= n <= N
    num_vehicles: jax.Array | None = None  # [] int32: m, 1 <= m <= M


@struct.dataclass
class State:
    """Environment state between two decisions."""

    instance: Instance
    time: jax.Array  # [] float32, minutes: the clock, never decreasing
    vehicle: jax.Array  # [] int32: the vehicle that acts next
    vehicle_node: jax.Array  # [M] int32: node each vehicle is at or committed to
    vehicle_avail: jax.Array  # [M] float32, minutes: when each vehicle is next free
    vehicle_done: jax.Array  # [M] bool: the vehicle takes no more decisions (padding: from t = 0)
    status: jax.Array  # [N] int32: customer status codes (jaxvrp.env.constants; ABSENT = padding)
    # Which legs have been driven (a leg is a (vehicle, destination node) pair, whose speed
    # the vehicle learns by driving it): what `jaxvrp.resample_unknown` must keep.
    visited_by: jax.Array  # [N] int32: vehicle that drove to each customer, -1 if none yet
    returned: jax.Array  # [M] bool: the vehicle has driven back to the depot at least once
    k1: jax.Array  # [] int32: number of other vehicles observed, 0 <= k1 <= min(K1, m-1)
    k2: jax.Array  # [] int32: number of customers observed, 1 <= k2 <= min(K2, n)
    total_reward: jax.Array  # [] float32: sum of every reward so far (init's included)
    step_count: jax.Array  # [] int32: decisions executed so far (no-op steps excluded)
    done: jax.Array  # [] bool: the episode has ended


@struct.dataclass
class Observation:
    """What the acting vehicle sees; unfilled slots are zero / masked.

    Features are in physical units relative to the acting vehicle's node and to now.
    `customer_features[i]` = (dx, dy, dist, ready - t, due - t, service, has_tw, price)
    of the i-th nearest observed customer; `vehicle_features[i]` = (dx, dy, dist,
    avail - t, done) of the i-th nearest observed other vehicle.
    """

    self_features: jax.Array  # [3] float32: (x, y, t) of the acting vehicle
    depot_features: jax.Array  # [3] float32: (dx, dy, dist) of the depot
    customer_features: jax.Array  # [K2, 8] float32
    customer_nodes: jax.Array  # [K2] int32: node 1..N in each slot, 0 where unfilled
    customer_mask: jax.Array  # [K2] bool: slot holds an observed PENDING customer
    action_mask: jax.Array  # [1+K2] bool: slot 0 = depot (always True), then customer_mask
    vehicle_features: jax.Array  # [K1, 5] float32
    vehicle_ids: jax.Array  # [K1] int32: observed vehicles, nearest first, 0 where unfilled
    vehicle_mask: jax.Array  # [K1] bool: slot holds an observed vehicle
    vehicle: jax.Array  # [] int32: index of the acting vehicle


@struct.dataclass
class TimeStep:
    """What `init` and `step` return besides the state."""

    observation: Observation  # the acting vehicle's view with the state's (k1, k2)
    reward: jax.Array  # [] float32: everything credited since the previous timestep
    done: jax.Array  # [] bool: the episode has ended
    extras: dict[str, Any]  # "invalid_action": [] bool, the step's action was not allowed


CUSTOMER_FEATURES = ("dx", "dy", "dist", "ready_rel", "due_rel", "service", "has_tw", "price")
VEHICLE_FEATURES = ("dx", "dy", "dist", "avail_rel", "done")
