"""The PO-VRPTW environment: a pure, jit-able discrete-event simulation (its rules: the
environment page of the docs)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.constants import ABSENT, DEPOT, EXPIRED, HIDDEN, LATE, PENDING, SERVED
from jaxvrp.env.generator import generate_instance
from jaxvrp.env.observation import (
    SELECTION_METHODS,
    build_observation,
    node_order_observation,
    node_position,
    squared_norm,
)
from jaxvrp.env.padding import check_sizes, present_customers, present_vehicles
from jaxvrp.env.types import Instance, Observation, State, TimeStep
from jaxvrp.env.validation import check_shapes, is_concrete, validate_instance


class VRPTW:
    """Multi-vehicle routing with time windows, stochastic travel and dynamic requests,
    seen by each vehicle through its k-nearest neighbourhood.

    One `step` is one decision of one vehicle; the clock then jumps to the next vehicle
    that becomes free (discrete-event simulation). Single-instance and pure: `jax.vmap`
    `init`/`step` for batches.

    - Observation (`jaxvrp.env.types.Observation`): the acting vehicle's position and the
      clock, the depot, its k2 nearest PENDING customers [K2, 8] and k1 nearest other
      vehicles [K1, 5], nearest first, with `customer_nodes [K2]`, `vehicle_ids [K1]`,
      their masks and `action_mask [1+K2]` (slot 0 = depot, always valid). The fully
      observable view of the same state is `observe(state, M-1, N)` (`observe_full`;
      `observe_nodes` is the same view in node order, without a sort).
    - Action: a node, int32 scalar: 0 = depot, 1..N = customers. A node outside the
      action mask is executed as "depot" and flagged in `extras["invalid_action"]`.
    - Reward: +price for an on-time visit, -penalty for a late visit or an expired
      customer, credited to the step during which it happened (float32 scalar).
    - Termination: every vehicle done, or no customer HIDDEN or PENDING; the rest then
      expire. Later steps are no-ops with reward 0. At most `config.max_steps` decisions.

    Example:
        env = VRPTW(EnvConfig(num_customers=50, num_vehicles=10))
        keys = jax.random.split(jax.random.key(0), 512)
        state, ts = jax.vmap(env.reset, in_axes=(0, None, None))(keys, 9, 20)
        node = ts.observation.customer_nodes[:, 0]  # nearest customer (0 = depot if none)
        state, ts = jax.jit(jax.vmap(env.step))(state, node)
    """

    def __init__(self, config: EnvConfig | None = None, *, selection: str = "auto"):
        """`selection`: how the k nearest are chosen, "auto" (by the sizes, measured:
        `jaxvrp.env.observation.selection_method`), "ranks" or "top_k" (the same
        observations either way)."""
        if selection not in ("auto", *SELECTION_METHODS):
            raise ValueError(
                f"selection must be one of {('auto', *SELECTION_METHODS)}; got {selection!r}"
            )
        self.config = config if config is not None else EnvConfig()
        self.selection = None if selection == "auto" else selection

    def __repr__(self) -> str:
        return f"VRPTW({self.config})"

    # ------------------------------------------------------------------ public API

    def generate(self, key: jax.Array) -> Instance:
        """A random instance of `config` (`generate_instance`). Consumes `key`."""
        return generate_instance(self.config, key)

    def reset(self, key: jax.Array, k1, k2) -> tuple[State, TimeStep]:
        """`init` on a freshly generated instance. Consumes `key`."""
        return self.init(self.generate(key), k1, k2)

    def init(self, instance: Instance, k1, k2) -> tuple[State, TimeStep]:
        """Starts an episode: every vehicle at the depot at t = 0, then advances to the
        first decision and observes it with (k1, k2).

        k1 in [0, K1] and k2 in [1, K2] (K1, K2 = `config.K1`, `config.K2`): concrete
        values outside raise `ValueError`; traced values are clipped into range. Either
        is then clamped to what the instance has (k1 <= m - 1, k2 <= n for an instance
        with n customers and m vehicles in its buffers; `jaxvrp.env.padding`), so the
        fully observable k = (M-1, N) is valid for every instance of a mixed batch.
        Concrete sizes outside [1, N] / [1, M] raise `ValueError`; traced ones are
        clipped.
        """
        cfg = self.config
        self._check_instance(instance)
        m, n = cfg.num_vehicles, cfg.num_customers
        n_inst = _size(instance.num_customers, n)
        m_inst = _size(instance.num_vehicles, m)
        # Fixed dtypes (floats float32, has_tw bool) whatever the caller built it from.
        floats = instance.replace(num_customers=None, num_vehicles=None)
        floats = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), floats)
        instance = floats.replace(
            has_tw=floats.has_tw != 0, num_customers=n_inst, num_vehicles=m_inst
        )
        present = present_customers(instance)
        reveal = instance.reveal
        if (
            cfg.dynamic_ratio == 0
            and not _is_traced(reveal)
            and not _is_traced(n_inst)
            and np.any(np.asarray(reveal)[np.asarray(present)] > 0)
        ):
            raise ValueError(
                "instance.reveal has times > 0 (dynamic requests) but EnvConfig.dynamic_ratio "
                "is 0, whose max_steps bound (2N + M) assumes none: set dynamic_ratio > 0"
            )
        k1 = jnp.minimum(_as_k(k1, "k1", 0, cfg.K1, "EnvConfig.max_k1"), m_inst - 1)
        k2 = jnp.minimum(_as_k(k2, "k2", 1, cfg.K2, "EnvConfig.max_k2"), n_inst)
        state = State(
            instance=instance,
            time=jnp.zeros((), jnp.float32),
            vehicle=jnp.zeros((), jnp.int32),
            vehicle_node=jnp.zeros((m,), jnp.int32),
            vehicle_avail=jnp.zeros((m,), jnp.float32),
            vehicle_done=~present_vehicles(instance),
            status=jnp.where(present, HIDDEN, ABSENT).astype(jnp.int32),
            visited_by=jnp.full((n,), -1, jnp.int32),
            returned=jnp.zeros((m,), bool),
            k1=k1,
            k2=k2,
            total_reward=jnp.zeros((), jnp.float32),
            step_count=jnp.zeros((), jnp.int32),
            done=jnp.zeros((), bool),
        )
        state, reward = self._advance(state)
        state = state.replace(total_reward=reward)
        return state, self._timestep(state, reward, jnp.zeros((), bool))

    def step(self, state: State, node: jax.Array) -> tuple[State, TimeStep]:
        """Executes `node` for the acting vehicle, then advances to the next decision.
        Deterministic; a no-op (reward 0) once the episode has ended."""
        node = self._as_node(node)
        moved, reward, valid = self._execute(state, node)
        moved, advance_reward = self._advance(moved)
        reward = reward + advance_reward
        moved = moved.replace(
            total_reward=state.total_reward + reward, step_count=state.step_count + 1
        )
        live = ~state.done
        # Select the dynamic fields only: the instance never changes, copying it is waste.
        dynamic = lambda s: s.replace(instance=None)  # noqa: E731
        kept = jax.tree.map(lambda a, b: jnp.where(live, a, b), dynamic(moved), dynamic(state))
        new_state = kept.replace(instance=state.instance)
        reward = jnp.where(live, reward, 0.0)
        return new_state, self._timestep(new_state, reward, live & ~valid)

    def observe(
        self, state: State, k1, k2, *, max_k1: int | None = None, max_k2: int | None = None
    ) -> Observation:
        """The acting vehicle's view of `state` with k1 vehicles and k2 customers.

        Buffers have `max_k1` x `max_k2` slots (static; default `config.K1`, `config.K2`,
        enlarged to a larger concrete k1 / k2, so `observe(state, M-1, N)` is the fully
        observable view). Concrete k outside [0, M-1] / [1, N] (or above an explicit
        buffer) raise `ValueError`; traced k are clipped to the buffer.
        """
        cfg = self.config
        b1 = _buffer(k1, max_k1, cfg.K1, 0, cfg.num_vehicles - 1, "max_k1")
        b2 = _buffer(k2, max_k2, cfg.K2, 1, cfg.num_customers, "max_k2")
        k1 = _as_k(k1, "k1", 0, b1, "max_k1 (or M-1 for a concrete k1)")
        k2 = _as_k(k2, "k2", 1, b2, "max_k2 (or N for a concrete k2)")
        return build_observation(state, k1, k2, b1, b2, self.selection)

    def observe_full(self, state: State) -> Observation:
        """The fully observable (expert / critic) view: k1 = M-1, k2 = N."""
        return self.observe(state, self.config.num_vehicles - 1, self.config.num_customers)

    def observe_nodes(self, state: State) -> Observation:
        """The fully observable view with its slots in node order, not by distance:
        customer slot j-1 holds node j while it is PENDING (empty otherwise), vehicle
        slot i the i-th other vehicle by index. The slots of `observe_full`, permuted,
        built without a sort in O(N + M): the view the FO expert and the centralized
        critic read (both policy variants are equivariant to slot order, so they give
        it the distribution over nodes they give `observe_full`)."""
        return node_order_observation(state)

    def check_k(self, k1, k2) -> None:
        """Raises `ValueError` unless concrete k1 (scalar or array) lie in [0, K1] and
        k2 in [1, K2]; traced values are not checked (`init` clips them)."""
        cfg = self.config
        for k, name, lo, hi, buf in (
            (k1, "k1", 0, cfg.K1, "EnvConfig.max_k1"),
            (k2, "k2", 1, cfg.K2, "EnvConfig.max_k2"),
        ):
            if not _is_traced(k):
                _check_concrete_k(k, name, lo, hi, buf)

    @property
    def max_steps(self) -> int:
        return self.config.max_steps

    # ------------------------------------------------------------------ dynamics

    def _execute(self, state: State, node: jax.Array) -> tuple[State, jax.Array, jax.Array]:
        """Applies `node` for the acting vehicle (rules 3 and 4 of the dynamics).

        Returns the state, the action's reward and whether `node` was allowed (a node
        outside the action mask is executed as the depot)."""
        cfg = self.config
        inst = state.instance
        n = cfg.num_customers
        t, v = state.time, state.vehicle
        here = state.vehicle_node[v]
        pos = node_position(inst, here)
        sq = squared_norm(inst.customer_xy - pos)  # [N]
        pending = state.status == PENDING

        # Allowed: the depot, or a PENDING customer among the k2 nearest.
        j = jnp.clip(node - 1, 0, n - 1)
        is_customer = (node >= 1) & (node <= n)
        # One gather for every per-customer value the action needs (fewer XLA kernels).
        row = jnp.stack(
            [inst.ready, inst.due, inst.service, inst.price, sq, pending.astype(jnp.float32)],
            axis=1,
        )[j]
        ready_j, due_j, service_j, price_j, sq_j, pending_j = (row[i] for i in range(6))
        # Customers nearer than j (its rank) and the next reveal time: one reduce over N.
        nearer = (sq < sq_j) | ((sq == sq_j) & (jnp.arange(n) < j))
        num_nearer, next_reveal = _count_and_min(
            nearer & pending, jnp.where(state.status == HIDDEN, inst.reveal, jnp.inf)
        )
        in_view = num_nearer < state.k2
        allowed = (node == DEPOT) | (is_customer & (pending_j > 0) & in_view)
        to_customer = is_customer & allowed
        node = jnp.where(to_customer, node, DEPOT)

        dist = jnp.sqrt(jnp.where(to_customer, sq_j, squared_norm(inst.depot_xy - pos)))
        arrival = t + dist / inst.speed[v, node]

        on_time = arrival <= due_j
        served_free = jnp.maximum(arrival, ready_j) + service_j
        customer_avail = jnp.where(on_time, served_free, arrival)
        customer_reward = jnp.where(on_time, price_j, -cfg.penalty)
        outcome = jnp.where(on_time, SERVED, LATE)

        # Reveal times are finite, so "some customer is hidden" is "the next reveal < inf".
        any_hidden = next_reveal < jnp.inf
        wait = here == DEPOT  # the depot chosen while at the depot
        depot_avail = jnp.where(wait, jnp.where(any_hidden, next_reveal, t), arrival)
        finished = wait & ~any_hidden

        avail = jnp.where(to_customer, customer_avail, depot_avail)
        done_v = (~to_customer & finished) | (avail >= cfg.horizon)
        reward = jnp.where(to_customer, customer_reward, 0.0)

        is_v = jnp.arange(cfg.num_vehicles) == v
        is_j = (jnp.arange(n) == j) & to_customer
        state = state.replace(
            vehicle_node=jnp.where(is_v, node, state.vehicle_node),
            vehicle_avail=jnp.where(is_v, avail, state.vehicle_avail),
            vehicle_done=jnp.where(is_v, done_v, state.vehicle_done),
            status=jnp.where(is_j, outcome, state.status),
            visited_by=jnp.where(is_j, v, state.visited_by),
            # Back to the depot from elsewhere (not a wait at it): the depot leg is driven.
            returned=state.returned | (is_v & ~to_customer & ~wait),
        )
        return state, reward, allowed

    def _advance(self, state: State) -> tuple[State, jax.Array]:
        """Moves to the next decision: acting vehicle, clock, reveals, expiries, end
        (rules 1, 2 and 5 of the dynamics). Returns the state and the penalties."""
        cfg = self.config
        inst = state.instance
        # A vehicle is done once its availability reaches H, so active ones are finite.
        first_free, candidate = _min_argmin(
            jnp.where(state.vehicle_done, jnp.inf, state.vehicle_avail)
        )
        any_active = first_free < jnp.inf
        vehicle = jnp.where(any_active, candidate, state.vehicle)
        time = jnp.where(any_active, jnp.maximum(state.time, first_free), state.time)

        status = jnp.where((state.status == HIDDEN) & (inst.reveal <= time), PENDING, state.status)
        expired = (status == PENDING) & (inst.due < time)
        status = jnp.where(expired, EXPIRED, status)
        open_ = (status == HIDDEN) | (status == PENDING)
        num_open, num_expired = _count2(open_, expired)
        done = ~any_active | (num_open == 0)
        status = jnp.where(open_ & done, EXPIRED, status)
        penalty = cfg.penalty * (num_expired + jnp.where(done, num_open, 0)).astype(jnp.float32)
        state = state.replace(vehicle=vehicle, time=time, status=status, done=done)
        return state, 0.0 - penalty  # not -penalty: no -0.0 rewards

    def _timestep(self, state: State, reward: jax.Array, invalid: jax.Array) -> TimeStep:
        obs = build_observation(
            state, state.k1, state.k2, self.config.K1, self.config.K2, self.selection
        )
        return TimeStep(
            observation=obs,
            reward=jnp.asarray(reward, jnp.float32),
            done=state.done,
            extras={"invalid_action": invalid},
        )

    # ------------------------------------------------------------------ validation

    def _as_node(self, node) -> jax.Array:
        """node as an int32 scalar. Integers outside 0..N stay outside it (clipped to -1 or
        N+1, never wrapped into range), so `step` runs them as the depot and flags them."""
        if np.ndim(node) != 0:
            raise ValueError(f"node must be a scalar integer; got shape {np.shape(node)}")
        n = self.config.num_customers
        if _is_traced(node):
            if not jnp.issubdtype(node.dtype, jnp.integer):
                raise ValueError(f"node must be an integer in 0..{n}; got dtype {node.dtype}")
            return jnp.clip(node, -1, n + 1).astype(jnp.int32)
        value = np.asarray(node)
        if not np.issubdtype(value.dtype, np.integer):
            raise ValueError(f"node must be an integer in 0..{n}; got {node!r}")
        return jnp.asarray(int(np.clip(int(value), -1, n + 1)), jnp.int32)

    def _check_instance(self, instance: Instance) -> None:
        """Shapes and sizes always; every value too when the instance is concrete
        (`validate_instance`; inside `jit` the values are taken as given, as its module
        docstring says)."""
        check_shapes(self.config, instance)
        if is_concrete(instance):
            validate_instance(self.config, instance)
        else:
            check_sizes(instance)


def _min_argmin(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(min, argmin) of a 1-D float array in one variadic reduce; ties to the lower index."""

    def better(a, b):
        (xa, ia), (xb, ib) = a, b
        take_b = (xb < xa) | ((xb == xa) & (ib < ia))
        return jnp.where(take_b, xb, xa), jnp.where(take_b, ib, ia)

    idx = jnp.arange(x.shape[0], dtype=jnp.int32)
    init = (jnp.asarray(jnp.inf, x.dtype), jnp.asarray(x.shape[0], jnp.int32))
    value, index = jax.lax.reduce((x, idx), init, better, (0,))
    return value, jnp.minimum(index, x.shape[0] - 1)


def _count2(a: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Counts of True in two 1-D bool arrays, in one variadic reduce."""
    zero = jnp.zeros((), jnp.int32)
    return jax.lax.reduce(
        (a.astype(jnp.int32), b.astype(jnp.int32)),
        (zero, zero),
        lambda p, q: (p[0] + q[0], p[1] + q[1]),
        (0,),
    )


def _count_and_min(a: jax.Array, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(count of True in `a`, min of `x`) over 1-D arrays, in one variadic reduce."""
    return jax.lax.reduce(
        (a.astype(jnp.int32), x),
        (jnp.zeros((), jnp.int32), jnp.asarray(jnp.inf, x.dtype)),
        lambda p, q: (p[0] + q[0], jnp.minimum(p[1], q[1])),
        (0,),
    )


def _size(value, full: int) -> jax.Array:
    """A per-instance size as an int32 scalar: `full` where None, clipped to [1, full]."""
    if value is None:
        return jnp.asarray(full, jnp.int32)
    return jnp.clip(jnp.asarray(value), 1, full).astype(jnp.int32)


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _check_concrete_k(k, name: str, lo: int, hi: int, buffer_name: str) -> np.ndarray:
    """Raises `ValueError` unless concrete k (a scalar or an array) are integers in
    [lo, hi]; returns them as a NumPy array."""
    value = np.asarray(k)
    if not np.issubdtype(value.dtype, np.integer):
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}]; got {k!r}")
    if value.size and (value.min() < lo or value.max() > hi):
        raise ValueError(
            f"{name} must be in [{lo}, {hi}] (the buffer size is set by {buffer_name}); "
            f"got {value.min()}" + ("" if value.ndim == 0 else f" .. {value.max()}")
        )
    return value


def _as_k(k, name: str, lo: int, hi: int, buffer_name: str) -> jax.Array:
    """k as an int32 scalar: validated if concrete, clipped if traced."""
    if np.ndim(k) != 0:
        raise ValueError(f"{name} must be a scalar integer; got shape {np.shape(k)}")
    if _is_traced(k):
        if not jnp.issubdtype(k.dtype, jnp.integer):
            raise ValueError(f"{name} must be an integer; got dtype {k.dtype}")
        return jnp.clip(k, lo, hi).astype(jnp.int32)
    return jnp.asarray(int(_check_concrete_k(k, name, lo, hi, buffer_name)), jnp.int32)


def _buffer(k, explicit: int | None, default: int, lo: int, full: int, name: str) -> int:
    """Static buffer size for `observe`: explicit, else the config's, grown to a concrete k."""
    if explicit is not None:
        if not isinstance(explicit, int) or not lo <= explicit <= full:
            raise ValueError(f"{name} must be an int in [{lo}, {full}]; got {explicit!r}")
        return explicit
    if _is_traced(k) or np.ndim(k) != 0:
        return default
    try:
        value = int(np.asarray(k))
    except (TypeError, ValueError):
        return default
    return max(default, min(value, full))  # a k above `full` then fails `_as_k` with [., full]
