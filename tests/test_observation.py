"""The k-nearest observation (`jaxvrp.env.observation`, SPEC section 3): features, slots,
ties, buffers, the full view, and k checked outside jit and clipped inside."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_instance

from jaxvrp import PENDING, VRPTW, EnvConfig


def test_ties_go_to_the_lower_index():
    config = EnvConfig(num_customers=4, num_vehicles=4, horizon=100.0)
    env = VRPTW(config)
    # Customers 1, 2, 4 all 5 km from the depot; 3 is nearer.
    inst = make_instance(
        config, depot=[10, 10], customers=[[13, 14], [15, 10], [11, 10], [6, 13]],
        ready=[0] * 4, due=[100] * 4, service=[10] * 4, reveal=[0] * 4,
    )  # fmt: skip
    state, ts = env.init(inst, 3, 4)
    obs = ts.observation
    assert np.asarray(obs.customer_nodes).tolist() == [3, 1, 2, 4]
    assert np.asarray(obs.vehicle_ids).tolist() == [1, 2, 3]  # all at the depot
    state, ts = env.step(state, 3)  # v0 -> customer 3 (1 km)
    assert int(state.vehicle) == 1  # v1..v3 free at 0: the lowest index acts
    # From the depot, vehicle 0 (at customer 3, 1 km) is nearest, then 2 and 3 (0 km)...
    assert np.asarray(ts.observation.vehicle_ids).tolist() == [2, 3, 0]


def test_observation_features_and_views(tiny_env, tiny_instance):
    state, ts = tiny_env.init(tiny_instance, 1, 2)
    state, ts = tiny_env.step(state, 1)  # v1 acts at t=0 from the depot; v0 at customer 1
    obs = ts.observation
    np.testing.assert_allclose(obs.self_features, [0.0, 0.0, 0.0])
    np.testing.assert_allclose(obs.depot_features, [0.0, 0.0, 0.0])
    # Pending: 2 (10 km) and 3 (10 km) -> tie to the lower index; K2 = 4 slots.
    assert np.asarray(obs.customer_nodes).tolist() == [2, 3, 0, 0]
    np.testing.assert_allclose(obs.customer_features[0], [0, 10, 10, 0, 8, 3, 1, 1])
    np.testing.assert_allclose(obs.vehicle_features[0], [3, 4, 5, 15, 0])
    assert np.asarray(obs.vehicle_ids).tolist() == [0]
    assert np.asarray(obs.vehicle_mask).tolist() == [True]
    # The fully observable view of the same state and a narrower one.
    full = tiny_env.observe(state, 1, 4)
    chex.assert_trees_all_equal(full, tiny_env.observe_full(state))
    assert np.asarray(full.customer_nodes).tolist() == [2, 3, 0, 0]
    narrow = tiny_env.observe(state, 0, 1)
    assert np.asarray(narrow.customer_nodes).tolist() == [2, 0, 0, 0]
    assert np.asarray(narrow.vehicle_mask).tolist() == [False]
    assert np.asarray(narrow.action_mask).tolist() == [True, True, False, False, False]


def test_small_buffers_and_full_view():
    config = EnvConfig(num_customers=12, num_vehicles=4, max_k1=1, max_k2=3)
    env = VRPTW(config)
    state, ts = env.reset(jax.random.key(0), 1, 3)
    chex.assert_shape(ts.observation.customer_features, (3, 8))
    chex.assert_shape(ts.observation.action_mask, (4,))
    chex.assert_shape(ts.observation.vehicle_ids, (1,))
    full = env.observe(state, 3, 12)
    chex.assert_shape(full.customer_features, (12, 8))
    chex.assert_shape(full.vehicle_features, (3, 5))
    chex.assert_trees_all_equal(full, env.observe_full(state))
    assert (
        np.asarray(full.customer_nodes[:3]).tolist()
        == np.asarray(ts.observation.customer_nodes).tolist()
    )
    with pytest.raises(ValueError, match="k2"):
        env.init(env.generate(jax.random.key(1)), 1, 4)  # above the K2 = 3 buffer
    with pytest.raises(ValueError, match="k2"):
        env.observe(state, 1, 13)  # above N
    with pytest.raises(ValueError, match="max_k2"):
        env.observe(state, 1, 1, max_k2=0)  # no slot for k2 >= 1


def test_traced_k_is_clipped(tiny_env, tiny_instance):
    init = jax.jit(tiny_env.init)
    state, ts = init(tiny_instance, jnp.int32(7), jnp.int32(0))
    assert (int(state.k1), int(state.k2)) == (1, 1)
    state, ts = init(tiny_instance, jnp.int32(-3), jnp.int32(99))
    assert (int(state.k1), int(state.k2)) == (0, 4)


def test_unobserved_changes_leave_the_observation_unchanged():
    """Nothing outside the k-nearest view reaches the observation (SPEC section 3)."""
    config = EnvConfig(num_customers=12, num_vehicles=5, dynamic_ratio=0.5)
    env = VRPTW(config)
    state, ts = env.reset(jax.random.key(4), 2, 4)
    state, ts = env.step(state, ts.observation.customer_nodes[0])
    obs = ts.observation
    seen = set(np.asarray(obs.customer_nodes[obs.customer_mask]) - 1)
    unseen = [j for j in range(12) if j not in seen]
    inst = state.instance
    far = jnp.asarray([1000.0, 1000.0])
    moved = inst.replace(
        customer_xy=inst.customer_xy.at[jnp.asarray(unseen)].set(far),
        ready=inst.ready.at[jnp.asarray(unseen)].add(7.0),
        due=inst.due.at[jnp.asarray(unseen)].add(9.0),
        service=inst.service.at[jnp.asarray(unseen)].add(3.0),
    )
    chex.assert_trees_all_equal(env.observe(state.replace(instance=moved), 2, 4), obs)
    # Vehicles beyond the k1 nearest: their availability and done flag are not seen.
    seen_v = set(np.asarray(obs.vehicle_ids[obs.vehicle_mask]))
    hidden_v = [m for m in range(5) if m not in seen_v and m != int(state.vehicle)]
    assert hidden_v
    other = state.replace(
        vehicle_avail=state.vehicle_avail.at[jnp.asarray(hidden_v)].add(50.0),
        vehicle_done=state.vehicle_done.at[jnp.asarray(hidden_v)].set(True),
    )
    chex.assert_trees_all_equal(env.observe(other, 2, 4), obs)
    # ... while a change to an observed customer shows.
    j = int(obs.customer_nodes[0]) - 1
    changed = state.replace(instance=inst.replace(due=inst.due.at[j].add(1.0)))
    assert not np.array_equal(env.observe(changed, 2, 4).customer_features, obs.customer_features)


def test_observe_clips_traced_k(tiny_env, tiny_instance):
    state, _ = tiny_env.init(tiny_instance, 1, 4)
    observe = jax.jit(tiny_env.observe)
    clipped = observe(state, jnp.int32(5), jnp.int32(-2))
    chex.assert_trees_all_equal(clipped, tiny_env.observe(state, 1, 1))


def test_the_fo_view_in_node_order_is_observe_full_permuted():
    config = EnvConfig(num_customers=30, num_vehicles=6)
    env = VRPTW(config)
    state, ts = env.reset(jax.random.key(3), 5, 30)
    step = jax.jit(env.step)
    for _ in range(9):  # vehicles spread out, customers served
        state, ts = step(state, ts.observation.customer_nodes[0])
    full, nodes = jax.jit(lambda s: (env.observe_full(s), env.observe_nodes(s)))(state)
    pending = np.asarray(state.status == PENDING)
    np.testing.assert_array_equal(nodes.customer_mask, pending)
    np.testing.assert_array_equal(nodes.customer_nodes, np.where(pending, np.arange(1, 31), 0))
    filled = np.asarray(full.customer_mask)
    rows = np.asarray(full.customer_nodes)[filled] - 1
    np.testing.assert_array_equal(nodes.customer_features[rows], full.customer_features[filled])
    assert not np.any(np.asarray(nodes.customer_features)[~pending])
    for name in ("self_features", "depot_features", "vehicle"):
        np.testing.assert_array_equal(getattr(nodes, name), getattr(full, name))
    # The same other vehicles, in index order instead of by distance.
    order = np.argsort(np.asarray(full.vehicle_ids))
    np.testing.assert_array_equal(nodes.vehicle_ids, np.asarray(full.vehicle_ids)[order])
    np.testing.assert_array_equal(nodes.vehicle_features, np.asarray(full.vehicle_features)[order])
    assert int(state.vehicle) not in np.asarray(nodes.vehicle_ids).tolist()
    np.testing.assert_array_equal(nodes.action_mask, np.concatenate([[True], pending]))
