"""Plain-NumPy reference of the routing dynamics and the observation, for parity tests.

This module is an independent, deliberately slow re-implementation of the environment:
one instance, Python loops, float64 arithmetic, mutable state. Tests drive it side by
side with the JAX environment and compare them decision by decision. It imports NumPy
only (no jax, no other jaxvrp module), so it can be loaded and trusted on its own.

Usage::

    env = ReferenceEnv(config, instance, k1=2, k2=5)
    obs = env.reset()
    while not env.done:
        node = int(obs["customer_nodes"][0])  # nearest pending customer, 0 = depot
        obs, reward, done, invalid = env.step(node)
"""

from __future__ import annotations

import math
import operator
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # type hints only: importing jaxvrp.env.config at run time is not needed
    from jaxvrp.env.config import EnvConfig

# Customer status codes, the same values as `jaxvrp.env.constants`, defined here so that this
# module never imports the package (whose `__init__` may import jax).
HIDDEN = 0
PENDING = 1
SERVED = 2
LATE = 3
EXPIRED = 4
DEPOT = 0

_INSTANCE_FIELDS = (
    "depot_xy",
    "customer_xy",
    "ready",
    "due",
    "service",
    "has_tw",
    "price",
    "reveal",
    "speed",
)


class ReferenceEnv:
    """One episode of the PO-VRPTW discrete-event simulation, in plain NumPy (float64).

    State (public, kept up to date after `reset` and every `step`):
      time: float, the clock in minutes (never decreases).
      vehicle: int, the acting vehicle (the one the current observation is for).
      status: [N] int, customer status codes (HIDDEN 0, PENDING 1, SERVED 2, LATE 3,
        EXPIRED 4); customer j (0-based) is node j + 1.
      vehicle_node: [M] int, node each vehicle is at or committed to (0 = depot).
      vehicle_avail: [M] float, when each vehicle is next free.
      vehicle_done: [M] bool, the vehicle takes no more decisions.
      total_reward: float, every reward so far, `reset`'s included.
      step_count: int, decisions executed (no-op steps after the end excluded).
      done: bool, the episode has ended.
      last_reward: float, the reward of the latest `reset` or `step`.
      last_invalid: bool, whether the latest `step`'s action was invalid.

    Dynamics (the environment page of the docs). The advance, run by `reset` and after
    every executed action, is, in order:

      1. if some vehicle is not done, the acting vehicle becomes the not-done vehicle
         with the smallest availability time (ties: lowest index) and the clock moves to
         max(clock, its availability); if every vehicle is done, clock and acting
         vehicle keep their values;
      2. every HIDDEN customer with reveal <= t becomes PENDING; then every PENDING
         customer with due < t (strict) becomes EXPIRED, reward -penalty each;
      5. the episode ends if every vehicle is done or no customer is HIDDEN or PENDING;
         then every HIDDEN or PENDING customer becomes EXPIRED, reward -penalty each.

    An action (3, 4) of acting vehicle v at time t, at node i:

      - customer node j: arrival = t + dist(i, j) / speed[v, j]. If arrival <= due:
        SERVED, +price, available at max(arrival, ready) + service; otherwise LATE,
        -penalty, available at arrival. Either way the vehicle is then at node j.
      - depot from a customer: the vehicle is at node 0, available at
        t + dist(i, 0) / speed[v, 0].
      - depot from the depot: if some customer is HIDDEN, the vehicle waits until the
        smallest reveal time among HIDDEN customers (all of them are > t, since the
        advance revealed the others); otherwise the vehicle is done and its availability
        is left unchanged.
      - then, whatever the action, the vehicle is done if its availability is >= H.

    A node is valid iff it is 0 or one of the customer nodes in the acting vehicle's
    observation with the env's (k1, k2). Anything else (a customer outside the
    observation, not PENDING, a node outside 0..N, a non-integer) is executed as the
    depot, with no penalty, and flagged invalid.

    Decisions where the rules leave room:

      - `step` before `reset` raises RuntimeError; `reset` may be called again and
        restarts the episode from time 0.
      - `step` after the end is a no-op returning (observation, 0.0, True, False); the
        invalid flag is False whatever the node.
      - A node that `operator.index` rejects (a float such as 1.0, None, ...) counts as
        invalid, like a node outside 0..N; NumPy integers and Python bools are integers.
      - The observation after the end is still the last acting vehicle's view at the
        last clock value (every customer is then final, so no customer slot is filled).
      - Time values (reveal, due, arrival) are compared exactly, in float64.
    """

    def __init__(self, config: EnvConfig | Any, instance: Any, k1: int, k2: int) -> None:
        """Store the instance as float64 arrays and check (k1, k2).

        Args:
          config: an `EnvConfig` (only num_customers, num_vehicles, horizon, penalty,
            K1 and K2 are read).
          instance: any object with the `Instance` fields as attributes.
          k1: number of other vehicles observed, 0 <= k1 <= config.K1.
          k2: number of customers observed, 1 <= k2 <= config.K2.

        Raises:
          ValueError: k1 or k2 out of range, or an instance field of the wrong shape.
        """
        self.config = config
        self.num_customers = int(config.num_customers)
        self.num_vehicles = int(config.num_vehicles)
        self.horizon = float(config.horizon)
        self.penalty = float(config.penalty)
        self.K1 = int(config.K1)
        self.K2 = int(config.K2)
        self.k1 = _check_k("k1", k1, 0, self.K1)
        self.k2 = _check_k("k2", k2, 1, self.K2)

        n, m = self.num_customers, self.num_vehicles
        shapes = {
            "depot_xy": (2,),
            "customer_xy": (n, 2),
            "ready": (n,),
            "due": (n,),
            "service": (n,),
            "has_tw": (n,),
            "price": (n,),
            "reveal": (n,),
            "speed": (m, n + 1),
        }
        for name in _INSTANCE_FIELDS:
            value = np.asarray(getattr(instance, name))
            if value.shape != shapes[name]:
                raise ValueError(
                    f"instance.{name} must have shape {shapes[name]}; got {value.shape}"
                )
        self.depot_xy = np.asarray(instance.depot_xy, dtype=np.float64)
        self.customer_xy = np.asarray(instance.customer_xy, dtype=np.float64)
        self.ready = np.asarray(instance.ready, dtype=np.float64)
        self.due = np.asarray(instance.due, dtype=np.float64)
        self.service = np.asarray(instance.service, dtype=np.float64)
        self.has_tw = np.asarray(instance.has_tw).astype(bool)
        self.price = np.asarray(instance.price, dtype=np.float64)
        self.reveal = np.asarray(instance.reveal, dtype=np.float64)
        self.speed = np.asarray(instance.speed, dtype=np.float64)
        # node_xy[0] is the depot, node_xy[j] (1..N) is customer j - 1.
        self.node_xy = np.concatenate([self.depot_xy[None, :], self.customer_xy], axis=0)

        self._started = False
        self._set_initial_state()

    # ------------------------------------------------------------------ episode API

    def reset(self) -> dict[str, Any]:
        """Start the episode: initial state, then advance to the first decision.

        Returns the acting vehicle's observation; `last_reward` holds the reward credited
        by the advance (expiries, and end penalties if the episode is over at once).
        """
        self._set_initial_state()
        self._started = True
        reward = self._advance()
        self.total_reward += reward
        self.last_reward = reward
        self.last_invalid = False
        return self.observe(self.k1, self.k2)

    def step(self, node: Any) -> tuple[dict[str, Any], float, bool, bool]:
        """Execute `node` for the acting vehicle, then advance to the next decision.

        Returns (observation, reward, done, invalid_action): the next acting vehicle's
        observation, everything credited by this step (action outcome, expiries, end
        penalties), whether the episode has ended, and whether `node` was invalid
        (then executed as the depot).
        """
        if not self._started:
            raise RuntimeError("call reset() before step()")
        if self.done:
            self.last_reward = 0.0
            self.last_invalid = False
            return self.observe(self.k1, self.k2), 0.0, True, False

        chosen = self._as_node(node)
        invalid = chosen is None or (chosen != DEPOT and chosen not in self._valid_customers())
        if invalid:
            chosen = DEPOT

        reward = self._execute(int(chosen))
        self.step_count += 1
        reward += self._advance()

        self.total_reward += reward
        self.last_reward = reward
        self.last_invalid = bool(invalid)
        return self.observe(self.k1, self.k2), reward, self.done, bool(invalid)

    def observe(
        self, k1: int, k2: int, K1: int | None = None, K2: int | None = None
    ) -> dict[str, Any]:
        """The acting vehicle's view with (k1, k2), padded to buffers of sizes (K1, K2).

        K1 and K2 default to config.K1 and config.K2; any view of the same state may be
        asked for (the FO view is `observe(M - 1, N)`). Features are relative to the
        acting vehicle's node position (x, y) and to the clock t.

        Returns a dict of NumPy arrays:
          self_features [3]: (x, y, t).
          depot_features [3]: (depot_x - x, depot_y - y, dist).
          customer_features [K2, 8]: per slot, nearest PENDING customer first,
            (cx - x, cy - y, dist, ready - t, due - t, service, has_tw, price); zeros in
            unfilled slots.
          customer_nodes [K2] int: node 1..N per slot, 0 where unfilled.
          customer_mask [K2] bool: the slot is filled.
          action_mask [1 + K2] bool: [True (depot)] + customer_mask.
          vehicle_features [K1, 5]: per slot, nearest other vehicle first,
            (vx - x, vy - y, dist, avail - t, done); zeros in unfilled slots.
          vehicle_ids [K1] int: vehicle index per slot, 0 where unfilled.
          vehicle_mask [K1] bool: the slot is filled.
          vehicle: int, the acting vehicle.

        Raises:
          ValueError: k1 not in [0, min(K1, M - 1)], k2 not in [1, min(K2, N)], or
            K1 > M - 1, K2 > N.
        """
        n, m = self.num_customers, self.num_vehicles
        size1 = self.K1 if K1 is None else _check_k("K1", K1, 0, m - 1)
        size2 = self.K2 if K2 is None else _check_k("K2", K2, 1, n)
        k1 = _check_k("k1", k1, 0, size1)
        k2 = _check_k("k2", k2, 1, size2)

        v = self.vehicle
        t = self.time
        x, y = self.node_xy[self.vehicle_node[v]]

        self_features = np.array([x, y, t], dtype=np.float64)
        dx, dy = self.depot_xy[0] - x, self.depot_xy[1] - y
        depot_features = np.array([dx, dy, math.sqrt(dx * dx + dy * dy)], dtype=np.float64)

        customer_features = np.zeros((size2, 8), dtype=np.float64)
        customer_nodes = np.zeros((size2,), dtype=np.int64)
        customer_mask = np.zeros((size2,), dtype=bool)
        for slot, j in enumerate(self._nearest_pending(k2)):
            cx, cy = self.customer_xy[j]
            dx, dy = cx - x, cy - y
            customer_features[slot] = (
                dx,
                dy,
                math.sqrt(dx * dx + dy * dy),
                self.ready[j] - t,
                self.due[j] - t,
                self.service[j],
                1.0 if self.has_tw[j] else 0.0,
                self.price[j],
            )
            customer_nodes[slot] = j + 1
            customer_mask[slot] = True

        vehicle_features = np.zeros((size1, 5), dtype=np.float64)
        vehicle_ids = np.zeros((size1,), dtype=np.int64)
        vehicle_mask = np.zeros((size1,), dtype=bool)
        for slot, u in enumerate(self._nearest_vehicles(k1)):
            ux, uy = self.node_xy[self.vehicle_node[u]]
            dx, dy = ux - x, uy - y
            vehicle_features[slot] = (
                dx,
                dy,
                math.sqrt(dx * dx + dy * dy),
                self.vehicle_avail[u] - t,
                1.0 if self.vehicle_done[u] else 0.0,
            )
            vehicle_ids[slot] = u
            vehicle_mask[slot] = True

        return {
            "self_features": self_features,
            "depot_features": depot_features,
            "customer_features": customer_features,
            "customer_nodes": customer_nodes,
            "customer_mask": customer_mask,
            "action_mask": np.concatenate([[True], customer_mask]),
            "vehicle_features": vehicle_features,
            "vehicle_ids": vehicle_ids,
            "vehicle_mask": vehicle_mask,
            "vehicle": int(v),
        }

    # ------------------------------------------------------------------ dynamics

    def _set_initial_state(self) -> None:
        """Time 0, every vehicle at the depot and free at 0, every customer HIDDEN."""
        n, m = self.num_customers, self.num_vehicles
        self.time = 0.0
        self.vehicle = 0
        self.status = np.full((n,), HIDDEN, dtype=np.int64)
        self.vehicle_node = np.zeros((m,), dtype=np.int64)
        self.vehicle_avail = np.zeros((m,), dtype=np.float64)
        self.vehicle_done = np.zeros((m,), dtype=bool)
        self.total_reward = 0.0
        self.step_count = 0
        self.done = False
        self.last_reward = 0.0
        self.last_invalid = False

    def _advance(self) -> float:
        """Rules 1, 2, 5 of the dynamics: pick the next acting vehicle, reveal, expire, maybe end.

        Returns the reward credited (expiries and end penalties, all <= 0).
        """
        reward = 0.0

        # 1. Next acting vehicle: the not-done one free first, ties to the lowest index
        #    (strict < while scanning in index order keeps the first minimum).
        best = None
        for u in range(self.num_vehicles):
            if self.vehicle_done[u]:
                continue
            if best is None or self.vehicle_avail[u] < self.vehicle_avail[best]:
                best = u
        if best is not None:
            self.vehicle = best
            self.time = max(self.time, float(self.vehicle_avail[best]))

        # 2. Reveal, then expire (a customer revealed now may expire at once).
        for j in range(self.num_customers):
            if self.status[j] == HIDDEN and self.reveal[j] <= self.time:
                self.status[j] = PENDING
        for j in range(self.num_customers):
            if self.status[j] == PENDING and self.due[j] < self.time:
                self.status[j] = EXPIRED
                reward -= self.penalty

        # 5. End of the episode, and the customers nobody will visit.
        open_customers = [
            j for j in range(self.num_customers) if self.status[j] in (HIDDEN, PENDING)
        ]
        if bool(np.all(self.vehicle_done)) or not open_customers:
            self.done = True
            for j in open_customers:
                self.status[j] = EXPIRED
                reward -= self.penalty
        return reward

    def _execute(self, node: int) -> float:
        """Rule 3 of the dynamics: the acting vehicle goes to `node` (already validated).

        Returns the action's reward (+price, -penalty or 0).
        """
        v = self.vehicle
        t = self.time
        here = int(self.vehicle_node[v])
        reward = 0.0

        if node != DEPOT:
            j = node - 1
            arrival = t + self._distance(here, node) / self.speed[v, node]
            if arrival <= self.due[j]:
                start = max(arrival, self.ready[j])
                self.status[j] = SERVED
                self.vehicle_avail[v] = start + self.service[j]
                reward += self.price[j]
            else:
                self.status[j] = LATE
                self.vehicle_avail[v] = arrival
                reward -= self.penalty
            self.vehicle_node[v] = node
        elif here != DEPOT:
            self.vehicle_node[v] = DEPOT
            self.vehicle_avail[v] = t + self._distance(here, DEPOT) / self.speed[v, DEPOT]
        else:
            hidden = [self.reveal[j] for j in range(self.num_customers) if self.status[j] == HIDDEN]
            if hidden:
                self.vehicle_avail[v] = min(hidden)  # the next reveal time, > t
            else:
                self.vehicle_done[v] = True

        if self.vehicle_avail[v] >= self.horizon:
            self.vehicle_done[v] = True
        return float(reward)

    # ------------------------------------------------------------------ helpers

    def _distance(self, a: int, b: int) -> float:
        """Euclidean distance between nodes a and b (0 = depot, j = customer j - 1)."""
        dx, dy = self.node_xy[b] - self.node_xy[a]
        return math.sqrt(dx * dx + dy * dy)

    def _nearest_pending(self, k2: int) -> list[int]:
        """Customer indices (0-based) of the k2 nearest PENDING customers, nearest first.

        Sorted by squared distance from the acting vehicle's node (exact on an integer
        grid), ties to the lower index.
        """
        x, y = self.node_xy[self.vehicle_node[self.vehicle]]
        keyed = []
        for j in range(self.num_customers):
            if self.status[j] == PENDING:
                dx, dy = self.customer_xy[j, 0] - x, self.customer_xy[j, 1] - y
                keyed.append((dx * dx + dy * dy, j))
        keyed.sort()
        return [j for _, j in keyed[:k2]]

    def _nearest_vehicles(self, k1: int) -> list[int]:
        """The k1 nearest other vehicles (done ones included), nearest first.

        Sorted by squared distance between the vehicles' nodes, ties to the lower index.
        """
        v = self.vehicle
        x, y = self.node_xy[self.vehicle_node[v]]
        keyed = []
        for u in range(self.num_vehicles):
            if u != v:
                ux, uy = self.node_xy[self.vehicle_node[u]]
                keyed.append(((ux - x) ** 2 + (uy - y) ** 2, u))
        keyed.sort()
        return [u for _, u in keyed[:k1]]

    def _valid_customers(self) -> set[int]:
        """Customer nodes the acting vehicle may choose: those in its (k1, k2) view."""
        return {j + 1 for j in self._nearest_pending(self.k2)}

    def _as_node(self, node: Any) -> int | None:
        """`node` as an int in 0..N, or None if it is not an integer in that range."""
        try:
            value = operator.index(node)
        except TypeError:
            return None
        if 0 <= value <= self.num_customers:
            return int(value)
        return None


def _check_k(name: str, value: Any, lo: int, hi: int) -> int:
    """`value` as an int in [lo, hi], else ValueError naming `name`."""
    try:
        k = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an int in [{lo}, {hi}]; got {value!r}") from None
    if not lo <= k <= hi:
        raise ValueError(f"{name} must be an int in [{lo}, {hi}]; got {value!r}")
    return int(k)
