"""The dynamics (`jaxvrp.env.dynamics`): hand-worked episodes of the tiny instance, the
rules of SPEC section 2 at their boundaries, and `VRPTW`'s contract (SPEC section 7)."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY_CONFIG, make_instance

from jaxvrp import EXPIRED, HIDDEN, LATE, PENDING, SERVED, VRPTW, EnvConfig


def _snapshot(state, ts):
    return dict(
        t=float(state.time),
        v=int(state.vehicle),
        r=float(ts.reward),
        done=bool(ts.done),
        status=np.asarray(state.status).tolist(),
        avail=np.asarray(state.vehicle_avail).tolist(),
        node=np.asarray(state.vehicle_node).tolist(),
        vdone=np.asarray(state.vehicle_done).tolist(),
    )


@pytest.mark.parametrize("jit", [False, True])
def test_hand_worked_episode(tiny_env, tiny_instance, jit):
    """Arrival, waiting for the ready time, a late visit, returns, depot waits until the
    next reveal, a reveal, an expiry and the end when nothing is open."""
    step = jax.jit(tiny_env.step) if jit else tiny_env.step
    state, ts = tiny_env.init(tiny_instance, 1, 4)
    # t=0: both vehicles free at 0 -> vehicle 0 (lowest index); 1-3 revealed, 4 hidden.
    assert _snapshot(state, ts) == dict(
        t=0.0, v=0, r=0.0, done=False, status=[PENDING, PENDING, PENDING, HIDDEN],
        avail=[0.0, 0.0], node=[0, 0], vdone=[False, False],
    )  # fmt: skip
    # The depot is 0 km away from every vehicle: observed customers sorted by distance.
    assert np.asarray(ts.observation.customer_nodes).tolist() == [1, 2, 3, 0]

    # v0 -> 1: arrival 5, waits for ready 10, serves 10..15: +1. Next: v1 at t=0.
    state, ts = step(state, 1)
    s = _snapshot(state, ts)
    assert (s["t"], s["v"], s["r"], s["avail"], s["status"][0]) == (
        0.0,
        1,
        1.0,
        [15.0, 0.0],
        SERVED,
    )
    # v1 -> 2: arrival 10 > due 8: late, -1, free at 10 at node 2. Next: v1 at 10.
    state, ts = step(state, 2)
    s = _snapshot(state, ts)
    assert (s["t"], s["v"], s["r"], s["avail"], s["node"]) == (10.0, 1, -1.0, [15.0, 10.0], [1, 2])
    assert s["status"][1] == LATE
    # v1 at (0, 10) -> depot: 10 km, free at 20. Next: v0 at 15.
    state, ts = step(state, 0)
    s = _snapshot(state, ts)
    assert (s["t"], s["v"], s["r"], s["avail"], s["node"]) == (15.0, 0, 0.0, [15.0, 20.0], [1, 0])
    # v0 at (3, 4) -> depot: 5 km, free at 20. Both free at 20 -> v0 (tie to the lower
    # index). Customer 3 (due 20) does not expire at t = 20: expiry is due < t.
    state, ts = step(state, 0)
    s = _snapshot(state, ts)
    assert (s["t"], s["v"], s["r"], s["status"][2]) == (20.0, 0, 0.0, PENDING)
    # v0 at the depot -> depot: waits for the next reveal (customer 4 at 30).
    state, ts = step(state, 0)
    s = _snapshot(state, ts)
    assert (s["t"], s["v"], s["r"], s["avail"], s["vdone"]) == (
        20.0,
        1,
        0.0,
        [30.0, 20.0],
        [False] * 2,
    )
    # v1 likewise; at t=30 customer 4 is revealed and customer 3 (due 20) expires: -1.
    state, ts = step(state, 0)
    s = _snapshot(state, ts)
    assert (s["t"], s["v"], s["r"]) == (30.0, 0, -1.0)
    assert s["status"] == [SERVED, LATE, EXPIRED, PENDING]
    assert np.asarray(ts.observation.customer_nodes).tolist() == [4, 0, 0, 0]
    # v0 -> 4: 4 km, arrival 34, served 34..39: +1; nothing is open any more: the end.
    state, ts = step(state, 4)
    s = _snapshot(state, ts)
    assert (s["r"], s["done"], s["status"]) == (1.0, True, [SERVED, LATE, EXPIRED, SERVED])
    assert float(state.total_reward) == 0.0  # 2 served - 1 late - 1 expired
    assert int(state.step_count) == 7
    # Steps after the end are no-ops with reward 0.
    before = state
    state, ts = step(state, 3)
    assert float(ts.reward) == 0.0 and bool(ts.done)
    assert not bool(ts.extras["invalid_action"])
    chex.assert_trees_all_equal(before, state)


def test_hand_worked_episode_with_per_vehicle_and_per_node_speeds(tiny_instance):
    """Travel time is dist / speed[acting vehicle, destination node].

    A fleet with factors (0.5, 2) and no noise (what `speed_factors=(0.5, 2.0)`,
    `speed_std=0` draw): speed[0] = 0.5 and speed[1] = 2 for every node; on top,
    speed[1, depot] = 4 and speed[0, customer 3] = 2.5. Every customer is known at t = 0.
    step | vehicle: from -> to | km | speed        | arrival    | service    | free at
    1    | v0: depot -> 1      | 5  | 0.5          | 0 + 10     | 10..15     | 15
    2    | v1: depot -> 2      | 10 | 2            | 0 + 5 <= 8 | 5..8       | 8
    3    | v1: 2 -> depot      | 10 | 4 (node 0)   | 8 + 2.5    |            | 10.5
    4    | v1: depot -> 4      | 4  | 2            | 10.5 + 2   | 12.5..17.5 | 17.5
    5    | v0: 1 -> 3          | 5  | 2.5 (node 3) | 15 + 2     | 17..21     | 21
    After step 5 nothing is open: the end, with the clock moved on to v1 at 17.5. At
    speed 1 customer 2 would be late (10 > 8); speeds read by the source node would
    give 13 (step 3), 11.5 (step 4) and a late 25 at customer 3 (step 5).
    """
    env = VRPTW(TINY_CONFIG)
    speed = jnp.asarray([[0.5] * 5, [2.0] * 5]).at[1, 0].set(4.0).at[0, 3].set(2.5)
    inst = tiny_instance.replace(speed=speed, reveal=jnp.zeros(4))
    state, ts = env.init(inst, 1, 4)
    seen = []
    for node in (1, 2, 0, 4, 3):
        state, ts = env.step(state, node)
        avail = np.asarray(state.vehicle_avail).tolist()
        seen.append((float(state.time), int(state.vehicle), float(ts.reward), avail))
    assert seen == [
        (0.0, 1, 1.0, [15.0, 0.0]),  # v0 served 1 at 10..15; v1 acts at t = 0
        (8.0, 1, 1.0, [15.0, 8.0]),  # v1 on time at 2: arrival 5
        (10.5, 1, 0.0, [15.0, 10.5]),  # back at the depot at 10.5
        (15.0, 0, 1.0, [15.0, 17.5]),  # 4 served 12.5..17.5; v0 acts at 15
        (17.5, 1, 1.0, [21.0, 17.5]),  # 3 served 17..21; the end (the clock moved on)
    ]
    assert bool(ts.done) and np.asarray(state.status).tolist() == [SERVED] * 4
    assert np.asarray(state.vehicle_node).tolist() == [3, 4]


@pytest.mark.parametrize("reveal", [100.0, 250.0])
def test_request_revealed_at_or_after_the_horizon_never_appears_and_expires_at_the_end(
    tiny_env, tiny_instance, reveal
):
    """Customers 3 and 4 are revealed at H = 100 or later: vehicles waiting for them at
    the depot are free at the reveal, >= H, so they are done; the episode ends with
    both still hidden, and they expire then."""
    inst = tiny_instance.replace(reveal=jnp.asarray([0.0, 0.0, reveal, reveal]))
    state, ts = tiny_env.init(inst, 1, 4)
    assert np.asarray(state.status).tolist() == [PENDING, PENDING, HIDDEN, HIDDEN]
    views = [ts.observation.customer_nodes]
    state, ts = tiny_env.step(state, 1)  # v0: served 10..15: +1; v1 acts at t = 0
    views.append(ts.observation.customer_nodes)
    state, ts = tiny_env.step(state, 0)  # v1 waits at the depot until the reveal: done
    views.append(ts.observation.customer_nodes)
    assert np.asarray(state.vehicle_done).tolist() == [False, True]
    assert np.asarray(state.vehicle_avail).tolist() == [15.0, reveal]
    # The clock moves to v0 at 15: customer 2 (due 8) expires.
    assert (float(state.time), int(state.vehicle), float(ts.reward)) == (15.0, 0, -1.0)
    state, ts = tiny_env.step(state, 0)  # v0 back at the depot at 20
    assert (float(state.time), int(state.vehicle), bool(ts.done)) == (20.0, 0, False)
    views.append(ts.observation.customer_nodes)
    assert not np.isin(np.asarray(views), [3, 4]).any()  # never observed
    state, ts = tiny_env.step(state, 0)  # v0 waits too: done; 3 and 4 expire unrevealed
    assert bool(ts.done) and float(ts.reward) == -2.0
    assert np.asarray(state.vehicle_done).tolist() == [True, True]
    assert np.asarray(state.vehicle_avail).tolist() == [reveal, reveal]
    assert np.asarray(state.status).tolist() == [SERVED, EXPIRED, EXPIRED, EXPIRED]
    assert float(state.time) == 20.0 and float(state.total_reward) == -2.0
    assert int(state.step_count) == 4


def test_end_of_episode_penalties_when_every_vehicle_is_done(tiny_env, tiny_instance):
    """Vehicles that finish at the depot leave the open customers to expire at the end."""
    state, ts = tiny_env.init(tiny_instance, 1, 4)
    state, ts = tiny_env.step(state, 0)  # v0 waits for the reveal at 30
    assert float(state.vehicle_avail[0]) == 30.0
    state, ts = tiny_env.step(state, 0)  # v1 too; at 30 customers 2 (due 8), 3 (due 20) expire
    assert (float(state.time), float(ts.reward)) == (30.0, -2.0)
    state, ts = tiny_env.step(state, 0)  # v0 at the depot, nothing hidden: done
    assert np.asarray(state.vehicle_done).tolist() == [True, False]
    assert float(ts.reward) == 0.0 and not bool(ts.done)
    state, ts = tiny_env.step(state, 0)  # v1 done too: the end; 1 and 4 expire
    assert bool(ts.done) and float(ts.reward) == -2.0
    assert np.asarray(state.status).tolist() == [EXPIRED] * 4
    assert float(state.total_reward) == -4.0
    assert (float(state.time), int(state.vehicle)) == (30.0, 1)  # kept at the end


def test_vehicle_done_when_availability_reaches_horizon(tiny_instance):
    env = VRPTW(dataclasses.replace(TINY_CONFIG, horizon=12.0))
    inst = tiny_instance.replace(due=jnp.asarray([12.0, 8.0, 12.0, 12.0]))
    state, _ = env.init(inst, 1, 4)
    state, ts = env.step(state, 1)  # v0: served 10..15 >= H = 12: done in this step
    assert np.asarray(state.vehicle_done).tolist() == [True, False]
    assert float(ts.reward) == 1.0


def test_invalid_action_is_executed_as_depot_and_flagged(tiny_env, tiny_instance):
    state, ts = tiny_env.init(tiny_instance, 1, 1)  # k2 = 1: only customer 1 observed
    assert np.asarray(ts.observation.action_mask).tolist() == [True, True, False, False, False]
    for bad in (2, 3, 4, -1, 5, 99):  # unobserved, hidden, out of range
        s, t = tiny_env.step(state, bad)
        d, td = tiny_env.step(state, 0)
        assert bool(t.extras["invalid_action"])
        assert float(t.reward) == 0.0  # no penalty
        chex.assert_trees_all_equal(s, d)
        chex.assert_trees_all_equal(t.observation, td.observation)
    s, t = tiny_env.step(state, 1)
    assert not bool(t.extras["invalid_action"])
    state, _ = tiny_env.step(state, 1)
    s, t = tiny_env.step(state, 1)  # already served
    assert bool(t.extras["invalid_action"])


@pytest.mark.parametrize(
    ("k1", "k2", "match"),
    [(-1, 2, "k1"), (2, 2, "k1"), (1, 0, "k2"), (1, 5, "k2"), (1.5, 2, "k1"), (1, "2", "k2")],
)
def test_init_rejects_k_out_of_range(tiny_env, tiny_instance, k1, k2, match):
    with pytest.raises(ValueError, match=match):
        tiny_env.init(tiny_instance, k1, k2)


@pytest.mark.parametrize("dynamic_ratio", [0.0, 0.5])
def test_jit_equals_no_jit(dynamic_ratio):
    # (N = 6 of which k2 = 4 in view, 3 vehicles: the episode op by op is the slow side)
    config = EnvConfig(num_customers=6, num_vehicles=3, dynamic_ratio=dynamic_ratio)
    env = VRPTW(config)
    inst = env.generate(jax.random.key(3))
    eager = env.init(inst, 1, 4)
    jitted = jax.jit(env.init)(inst, 1, 4)
    step = jax.jit(env.step)
    rng = np.random.default_rng(0)
    for _ in range(config.max_steps):
        chex.assert_trees_all_close(eager, jitted, rtol=1e-6)
        mask = np.asarray(eager[1].observation.action_mask)
        slot = rng.choice(np.flatnonzero(mask))
        node = 0 if slot == 0 else int(eager[1].observation.customer_nodes[slot - 1])
        eager = env.step(eager[0], node)
        jitted = step(jitted[0], node)
    assert bool(eager[0].done)


def test_step_and_init_compile_once(tiny_env, tiny_instance):
    init = jax.jit(chex.assert_max_traces(tiny_env.init, n=1))
    step = jax.jit(chex.assert_max_traces(tiny_env.step, n=1))
    state, ts = init(tiny_instance, jnp.int32(1), jnp.int32(2))
    state, ts = init(tiny_instance, jnp.int32(0), jnp.int32(3))
    for node in (1, 0, 2, 0, 4, 3, 0):
        state, ts = step(state, jnp.int32(node))
    chex.clear_trace_counter()
    batched = jax.jit(jax.vmap(chex.assert_max_traces(tiny_env.step, n=1)))
    states = jax.tree.map(lambda x: jnp.stack([x, x]), state)
    for _ in range(2):
        batched(states, jnp.asarray([0, 1], jnp.int32))


def test_reset_is_deterministic_in_the_key():
    env = VRPTW(EnvConfig(num_customers=8, num_vehicles=3))
    reset = jax.jit(env.reset, static_argnums=(1, 2))
    a = reset(jax.random.key(5), 2, 8)
    b = reset(jax.random.key(5), 2, 8)
    c = reset(jax.random.key(6), 2, 8)
    chex.assert_trees_all_equal(a, b)
    assert not np.array_equal(a[0].instance.customer_xy, c[0].instance.customer_xy)


def test_batch_of_512_and_finite_observations():
    env = VRPTW(EnvConfig())
    keys = jax.random.split(jax.random.key(0), 512)
    k2 = jnp.arange(512) % 50 + 1
    state, ts = jax.jit(jax.vmap(env.reset))(keys, jnp.full((512,), 9), k2)
    chex.assert_shape(ts.observation.customer_features, (512, 50, 8))
    chex.assert_shape(ts.observation.action_mask, (512, 51))
    chex.assert_tree_all_finite(ts.observation)
    np.testing.assert_array_equal(ts.observation.customer_mask.sum(1), k2)


@pytest.mark.parametrize(("n", "m", "dynamic_ratio"), [(1, 1, 0.0), (3, 1, 1.0), (1, 4, 0.0)])
def test_smallest_sizes_run_to_the_end(n, m, dynamic_ratio):
    env = VRPTW(EnvConfig(num_customers=n, num_vehicles=m, dynamic_ratio=dynamic_ratio))
    state, ts = jax.jit(env.reset, static_argnums=(1, 2))(jax.random.key(0), 0, 1)
    chex.assert_shape(ts.observation.vehicle_ids, (m - 1,))
    step = jax.jit(env.step)
    for _ in range(env.max_steps):
        state, ts = step(state, ts.observation.customer_nodes[0])
    assert bool(state.done)
    assert abs(float(state.total_reward)) <= n


def test_init_fixes_dtypes(tiny_env, tiny_instance):
    as_ints = jax.tree.map(lambda x: np.asarray(x).astype(np.int64), tiny_instance)
    state, _ = tiny_env.init(as_ints, 1, 2)
    assert state.instance.customer_xy.dtype == jnp.float32
    assert state.instance.has_tw.dtype == jnp.bool_
    reference, _ = tiny_env.init(tiny_instance, 1, 2)
    chex.assert_trees_all_equal(state, reference)


def test_prices_and_penalty_other_than_one(tiny_instance):
    env = VRPTW(dataclasses.replace(TINY_CONFIG, penalty=2.5))
    inst = tiny_instance.replace(price=jnp.asarray([2.0, 1.0, 1.0, 3.0]))
    state, _ = env.init(inst, 1, 4)
    rewards = []
    for node in (1, 2, 0, 0, 0, 0, 4):  # the hand-worked episode above
        state, ts = env.step(state, node)
        rewards.append(float(ts.reward))
    assert rewards == [2.0, -2.5, 0.0, 0.0, 0.0, -2.5, 3.0]
    assert bool(state.done) and float(state.total_reward) == 2.0 + 3.0 - 2 * 2.5


def test_total_reward_includes_the_reward_of_init(tiny_env, tiny_instance):
    inst = tiny_instance.replace(due=jnp.asarray([50.0, -1.0, 20.0, 100.0]))  # 2 is overdue
    state, ts = tiny_env.init(inst, 1, 4)
    assert float(ts.reward) == -1.0 and float(state.total_reward) == -1.0
    assert int(state.status[1]) == EXPIRED


def test_exact_boundaries_arrival_at_due_reveal_at_now_free_at_horizon():
    config = EnvConfig(num_customers=2, num_vehicles=2, horizon=10.0, dynamic_ratio=0.5)
    env = VRPTW(config)
    inst = make_instance(
        config, depot=[0, 0], customers=[[3, 4], [0, 1]], ready=[0, 0], due=[5, 10],
        service=[5, 4], reveal=[0, 5], has_tw=[True, False],
    )  # fmt: skip
    state, _ = env.init(inst, 1, 2)
    state, ts = env.step(state, 1)  # arrival 5 == due 5: served; free at 10 == H: done
    assert int(state.status[0]) == SERVED and float(ts.reward) == 1.0
    assert np.asarray(state.vehicle_done).tolist() == [True, False]
    state, ts = env.step(state, 0)  # v1 waits for the reveal at 5; revealed at t == 5
    assert float(state.time) == 5.0 and int(state.status[1]) == PENDING
    state, ts = env.step(state, 2)  # 1 km, served 6..10: done, nothing open: the end
    assert bool(ts.done) and float(state.total_reward) == 2.0


def test_dtypes_of_state_timestep_and_observation(tiny_env, tiny_instance):
    state, ts = tiny_env.step(*tiny_env.init(tiny_instance, 1, 4)[:1], 1)
    floats = (state.time, state.vehicle_avail, state.total_reward, ts.reward)
    ints = (state.vehicle, state.vehicle_node, state.status, state.step_count, state.k1)
    bools = (state.vehicle_done, state.done, ts.done, ts.extras["invalid_action"])
    obs = ts.observation
    assert all(x.dtype == jnp.float32 for x in (*floats, obs.customer_features))
    assert all(x.dtype == jnp.int32 for x in (*ints, obs.customer_nodes, obs.vehicle_ids))
    assert all(x.dtype == jnp.bool_ for x in (*bools, obs.action_mask, obs.vehicle_mask))


@pytest.mark.parametrize("node", [2**32 + 1, -(2**32) + 1, 2**31, np.int64(2**32 + 1), -5])
def test_huge_or_negative_nodes_run_as_the_depot(tiny_env, tiny_instance, node):
    state, _ = tiny_env.init(tiny_instance, 1, 4)
    s, t = tiny_env.step(state, node)
    d, _ = tiny_env.step(state, 0)
    assert bool(t.extras["invalid_action"])
    chex.assert_trees_all_equal(s, d)


@pytest.mark.parametrize("node", [1.5, np.float32(2.0), True, jnp.asarray([1, 2])])
def test_step_rejects_non_integer_nodes(tiny_env, tiny_instance, node):
    state, _ = tiny_env.init(tiny_instance, 1, 4)
    with pytest.raises(ValueError, match="node"):
        tiny_env.step(state, node)
    with pytest.raises(ValueError, match="node"):
        jax.jit(tiny_env.step)(state, jnp.asarray(node, jnp.float32))


def test_static_config_rejects_instances_with_reveals(tiny_instance):
    env = VRPTW(dataclasses.replace(TINY_CONFIG, dynamic_ratio=0.0))
    with pytest.raises(ValueError, match="dynamic_ratio"):
        env.init(tiny_instance, 1, 4)
    env.init(tiny_instance.replace(reveal=jnp.zeros(4)), 1, 4)
