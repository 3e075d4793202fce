"""The masks a policy's logits carry (`jaxvrp.policy.masks`): the depot guard on the
hand-worked instance, and the node-order mask against the comparison it replaced."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvrp import SERVED, ModelConfig, PolicyModel
from jaxvrp.policy import masks

V = 1.0  # the tiny instance's mean speed (conftest: 1 km/min everywhere)


def _at_depot(tiny_env, tiny_instance, served=(), time=0.0):
    """Vehicle 0 deciding at the depot at `time`, customers `served` already served."""
    state, _ = tiny_env.init(tiny_instance, 1, 4)
    status = state.status
    for node in served:
        status = status.at[node - 1].set(SERVED)
    return state.replace(status=status, time=jnp.float32(time))


def _depot_allowed(env, state, k2, guard=True):
    obs = jax.jit(env.observe, static_argnums=(1, 2))(state, 1, k2)
    return bool(jax.jit(masks.action_mask, static_argnums=(1, 2))(obs, V, guard)[0])


def test_the_depot_guard_refuses_the_depot_only_at_the_depot_with_a_reachable_customer_seen(
    tiny_env, tiny_instance
):
    # t = 0 at the depot: customer 1 (5 km, due 50) is nearest and reachable.
    state = _at_depot(tiny_env, tiny_instance)
    assert not _depot_allowed(tiny_env, state, 1)
    assert _depot_allowed(tiny_env, state, 1, guard=False)  # the option off: as before
    assert bool(tiny_env.observe(state, 1, 1).action_mask[0])  # the environment's mask is kept
    # Customer 1 served: 2 (10 km, due 8: unreachable) and 3 (10 km, due 20) tie at 10 km,
    # 2 first. With k2 = 1 only 2 is seen: the vehicle may retire; with k2 = 2 it sees 3.
    state = _at_depot(tiny_env, tiny_instance, served=(1,))
    assert _depot_allowed(tiny_env, state, 1)
    assert not _depot_allowed(tiny_env, state, 2)
    # "Before its due time" as the environment's on-time rule: arrival <= due.
    assert not _depot_allowed(tiny_env, state.replace(time=jnp.float32(10.0)), 2)
    assert _depot_allowed(tiny_env, state.replace(time=jnp.float32(10.5)), 2)
    on_time, _ = tiny_env.step(state.replace(time=jnp.float32(10.0)), 3)
    assert int(on_time.status[2]) == SERVED
    # Away from the depot (vehicle 0 at customer 1) the depot is a trip back: allowed.
    away = _at_depot(tiny_env, tiny_instance, served=(1,))
    away = away.replace(vehicle_node=away.vehicle_node.at[0].set(1))
    assert _depot_allowed(tiny_env, away, 2)
    # Nothing pending: the depot is the only action, and allowed.
    assert _depot_allowed(tiny_env, _at_depot(tiny_env, tiny_instance, served=(1, 2, 3)), 4)


@pytest.mark.parametrize("guard", [True, False])
def test_the_policys_logits_carry_the_guard_as_its_config_says(tiny_env, tiny_instance, guard):
    model = PolicyModel.create(
        ModelConfig.small(variant="fast", depot_guard=guard), tiny_env.config
    )
    params = model.init(jax.random.key(0))
    obs = tiny_env.observe(_at_depot(tiny_env, tiny_instance), 1, 2)
    logits, _ = jax.jit(model.apply)(params, obs)
    fmin = jnp.finfo(jnp.float32).min
    assert bool(logits[0] == fmin) is guard
    np.testing.assert_array_equal(np.asarray(logits[1:] == fmin), ~np.asarray(obs.action_mask[1:]))


def _slots(key, num_customers: int, num_slots: int):
    """A random observation's slot nodes and mask: distinct nodes, some slots empty."""
    nodes = jax.random.permutation(key, jnp.arange(1, num_customers + 1))[:num_slots]
    filled = jax.random.bernoulli(jax.random.fold_in(key, 1), 0.7, (num_slots,))
    return jnp.where(filled, nodes, 0).astype(jnp.int32), filled


def test_node_mask_by_scatter_equals_the_comparison_it_replaced():
    """At N = 1,000 (the [K2, N] comparison was 1,285 of the 1,474 us of an FO decision)
    for an FO buffer (K2 = N) and a PO one (K2 = 20)."""
    n = 1000
    for num_slots in (n, 20):
        nodes, filled = _slots(jax.random.key(num_slots), n, num_slots)
        hit = (nodes[:, None] == jnp.arange(1, n + 1)[None, :]) & filled[:, None]
        old = jnp.any(hit, axis=0)

        def new_mask(nodes, filled):
            obs = type("Obs", (), {"customer_nodes": nodes, "customer_mask": filled})()
            return masks.node_mask(obs, n)

        new = jax.jit(new_mask)(nodes, filled)
        np.testing.assert_array_equal(new, old)
        assert int(new.sum()) == int(filled.sum())
