"""The shared rollout and the heuristic policies."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvrp import (
    VRPTW,
    EnvConfig,
    batch_reset,
    heuristic_policies,
    make_earliest_due_feasible,
    make_nearest_feasible,
    random_policy,
    rollout,
)
from jaxvrp.env.heuristics import slot_to_node

# One xdist worker runs this module (pyproject: --dist loadgroup): its module fixtures and
# cached programs are built once, not once per worker.
pytestmark = pytest.mark.xdist_group("rollout")

CONFIG = EnvConfig(num_customers=10, num_vehicles=3, dynamic_ratio=0.3)
ENV = VRPTW(CONFIG)


@pytest.fixture(scope="module")
def batch():
    return batch_reset(ENV, jax.random.key(0), 8, 2, 6)


@pytest.fixture(scope="module")
def nearest_rollout(batch):
    policy = make_nearest_feasible(CONFIG)
    run = jax.jit(lambda k, s, t: rollout(ENV, policy, k, s, t, record_observations=True))
    return run(jax.random.key(1), *batch)


def test_rollout_shapes_and_reward_accounting(batch, nearest_rollout):
    final, final_ts, traj = nearest_rollout
    t = CONFIG.max_steps
    chex.assert_shape([traj.action, traj.reward, traj.done, traj.valid, traj.time], (8, t))
    chex.assert_shape(traj.observation.customer_features, (8, t, 10, 8))
    assert bool(final.done.all())
    np.testing.assert_allclose(
        traj.reward.sum(1) + batch[0].total_reward, final.total_reward, rtol=1e-6
    )
    np.testing.assert_array_equal(traj.valid.sum(1), final.step_count)
    # Valid decisions form a prefix, and rewards vanish after the end.
    valid = np.asarray(traj.valid)
    assert (np.diff(valid.astype(int), axis=1) <= 0).all()
    assert (np.asarray(traj.reward)[~valid] == 0).all()


def test_rollout_matches_a_python_loop_of_steps(batch, nearest_rollout):
    policy = make_nearest_feasible(CONFIG)
    step = jax.jit(jax.vmap(ENV.step))
    act = jax.jit(jax.vmap(lambda s, t: policy(None, s, t, None)[0]))
    state, ts = batch
    actions = []
    for _ in range(CONFIG.max_steps):
        node = act(state, ts)
        actions.append(node)
        state, ts = step(state, node)
    final, _, traj = nearest_rollout
    chex.assert_trees_all_equal(final, state)
    np.testing.assert_array_equal(np.stack(actions, 1), traj.action)


def test_extra_steps_after_the_batch_ended_change_nothing(batch, nearest_rollout):
    policy = make_nearest_feasible(CONFIG)
    longer = jax.jit(lambda k, s, t: rollout(ENV, policy, k, s, t, num_steps=3 * CONFIG.max_steps))
    final, final_ts, traj = longer(jax.random.key(1), *batch)
    chex.assert_trees_all_equal(final, nearest_rollout[0])
    chex.assert_trees_all_equal(final_ts, nearest_rollout[1])
    assert not bool(traj.valid[:, CONFIG.max_steps :].any())
    assert float(jnp.abs(traj.reward[:, CONFIG.max_steps :]).sum()) == 0.0


def random_or_depot(key, state, timestep, carry):
    """`random_policy`, or the depot with probability `p_depot`; with `shuttle`, back to
    the depot after every visit and from the depot a random observed customer (the
    depot if none): long episodes. carry = (p_depot, shuttle), one per episode. Its info
    per decision: a one, the node and the action mask."""
    p_depot, shuttle = carry
    k_depot, k_random = jax.random.split(key)
    obs = timestep.observation
    node, _, _ = random_policy(k_random, state, timestep)
    node = jnp.where(jax.random.uniform(k_depot) < p_depot, 0, node)
    no_customer = ~jnp.any(obs.customer_mask)
    customers_only = obs.replace(action_mask=obs.action_mask.at[0].set(no_customer))
    customer, _, _ = random_policy(k_random, state, timestep.replace(observation=customers_only))
    at_depot = state.vehicle_node[state.vehicle] == 0
    node = jnp.where(shuttle, jnp.where(at_depot, customer, 0), node)
    info = {"one": jnp.ones(()), "node": node, "mask": obs.action_mask}
    return node, info, carry


@pytest.fixture(scope="module")
def longer_random_rollouts(batch):
    """{"static", "dynamic"}: (config, rollout) of `random_or_depot` (p_depot 0, 0.3, 0.7,
    1, then 4 shuttles; k2 1..8) on the batch's instances under a scan 20 steps longer
    than `max_steps`.
    "static" has no reveals; in "dynamic" customer j is revealed at 10 j: N distinct
    reveal times, the most the bound allows for (each a wait of every vehicle)."""
    n = CONFIG.num_customers
    instances = batch[0].instance
    k1, k2 = jnp.full((8,), 2), jnp.arange(8) + 1
    modes = (jnp.asarray([0.0, 0.3, 0.7, 1.0] * 2), jnp.arange(8) >= 4)  # (p_depot, shuttle)
    out = {}
    for name, ratio, reveal in [
        ("static", 0.0, jnp.zeros(n)),
        ("dynamic", CONFIG.dynamic_ratio, 10.0 * jnp.arange(1, n + 1)),
    ]:
        config = dataclasses.replace(CONFIG, dynamic_ratio=ratio)
        env = VRPTW(config)

        def run(key, reveal, env=env, steps=config.max_steps + 20):
            insts = instances.replace(reveal=jnp.broadcast_to(reveal, instances.reveal.shape))
            state, ts = jax.vmap(env.init)(insts, k1, k2)
            return rollout(env, random_or_depot, key, state, ts, modes, num_steps=steps)

        out[name] = config, jax.jit(run)(jax.random.key(12), reveal)
    return out


@pytest.mark.parametrize("name", ["static", "dynamic"])
def test_random_episodes_end_within_max_steps_under_a_longer_scan(longer_random_rollouts, name):
    config, (final, _, traj) = longer_random_rollouts[name]
    assert traj.valid.shape[1] == config.max_steps + 20  # room to overrun the bound
    assert bool(final.done.all())
    lengths = np.asarray(traj.valid.sum(1))
    assert (lengths <= config.max_steps).all(), (lengths, config.max_steps)
    np.testing.assert_array_equal(lengths, final.step_count)
    # Always the depot (episode 3): every vehicle waits at each of the R distinct reveal
    # times, then finishes: M (R + 1) decisions, the bound's wait term reached.
    reveals = config.num_customers if name == "dynamic" else 0
    assert lengths[3] == config.num_vehicles * (reveals + 1)


def test_info_and_action_are_zero_after_an_episode_ends_while_others_go_on(
    longer_random_rollouts,
):
    _, (_, _, traj) = longer_random_rollouts["dynamic"]
    valid = np.asarray(traj.valid)
    batch_live = valid.any(axis=0)  # [T]: some episode still runs (live scan steps)
    ended_early = ~valid & batch_live[None]
    assert ended_early.sum() > 20  # the case under test: not the batch-level idle step
    np.testing.assert_array_equal(traj.info["one"], valid.astype(np.float32))
    assert not np.asarray(traj.info["node"])[~valid].any()
    assert not np.asarray(traj.info["mask"])[~valid].any()
    assert not np.asarray(traj.action)[~valid].any()
    assert np.asarray(traj.info["mask"])[valid, 0].all()  # live decisions are recorded


def test_full_observations_are_recorded_on_request(batch):
    run = jax.jit(
        lambda k, s, t: rollout(ENV, random_policy, k, s, t, record_full_observations=True)
    )
    _, _, traj = run(jax.random.key(2), *batch)
    chex.assert_shape(traj.full_observation.vehicle_ids, (8, CONFIG.max_steps, 2))
    assert traj.observation is None


def _observation_with(mask, dist, due_rel):
    state, ts = ENV.reset(jax.random.key(0), 2, 10)
    obs = ts.observation
    feats = obs.customer_features.at[:, 2].set(jnp.asarray(dist, jnp.float32))
    feats = feats.at[:, 4].set(jnp.asarray(due_rel, jnp.float32))
    mask = jnp.asarray(mask)
    return state, ts.replace(
        observation=obs.replace(
            customer_features=feats,
            customer_mask=mask,
            action_mask=jnp.concatenate([jnp.ones((1,), bool), mask]),
            customer_nodes=jnp.where(mask, jnp.arange(1, 11) * 10 % 11, 0),
        )
    )


def test_nearest_and_earliest_due_feasible_choices():
    mask = [True] * 6 + [False] * 4
    dist = [1, 2, 3, 4, 5, 6, 0, 0, 0, 0]
    due_rel = [0.5, 50, 40, 100, 3, 60, 0, 0, 0, 0]  # slot 0 unreachable; slot 4 too (5 > 3)
    state, ts = _observation_with(mask, dist, due_rel)
    near = make_nearest_feasible(CONFIG)(None, state, ts)[0]
    edd = make_earliest_due_feasible(CONFIG)(None, state, ts)[0]
    assert int(near) == int(ts.observation.customer_nodes[1])
    assert int(edd) == int(ts.observation.customer_nodes[2])
    # Nothing feasible: the depot.
    state, ts = _observation_with(mask, dist, [0.0] * 10)
    assert int(make_nearest_feasible(CONFIG)(None, state, ts)[0]) == 0
    assert int(make_earliest_due_feasible(CONFIG)(None, state, ts)[0]) == 0


def test_random_policy_is_uniform_over_valid_slots():
    mask = [True, False, True, True, False, False, False, False, False, False]
    state, ts = _observation_with(mask, [1.0] * 10, [100.0] * 10)
    keys = jax.random.split(jax.random.key(3), 4000)
    nodes = jax.vmap(lambda k: random_policy(k, state, ts)[0])(keys)
    valid = {0} | {int(n) for n in np.asarray(ts.observation.customer_nodes) if n}
    counts = {n: int((nodes == n).sum()) for n in valid}
    assert set(np.unique(nodes).tolist()) == valid
    for c in counts.values():  # 4 valid slots: 1000 each, 4 sigma ~ 110
        assert abs(c - 1000) < 120


def test_slot_to_node():
    _, ts = ENV.reset(jax.random.key(0), 2, 3)
    obs = ts.observation
    assert int(slot_to_node(obs, 0)) == 0
    assert int(slot_to_node(obs, 2)) == int(obs.customer_nodes[1])


def test_heuristics_beat_random_on_a_batch():
    config = EnvConfig(num_customers=20, num_vehicles=4)
    env = VRPTW(config)
    state, ts = batch_reset(env, jax.random.key(7), 128, 3, 20)
    rewards = {}
    for name, policy in heuristic_policies(config).items():
        final, _, traj = jax.jit(lambda k, s, t, p=policy: rollout(env, p, k, s, t))(
            jax.random.key(8), state, ts
        )
        assert not bool(traj.invalid_action.any())
        rewards[name] = float(final.total_reward.mean())
    assert rewards["earliest_due_feasible"] > rewards["random"]
    assert rewards["nearest_feasible"] > rewards["random"]


def test_batch_reset_validates_concrete_k():
    with pytest.raises(ValueError, match="k1"):
        batch_reset(ENV, jax.random.key(0), 4, 3, 5)
    with pytest.raises(ValueError, match="k2"):
        batch_reset(ENV, jax.random.key(0), 4, 1, jnp.asarray([1, 2, 0, 3]))


def test_the_jitted_rollout_traces_once_for_two_batches(batch):
    """Re-tracing guard: a second batch of the same shapes (other instances, other k)
    reuses the compiled rollout."""
    policy = make_nearest_feasible(CONFIG)
    chex.clear_trace_counter()
    traced = chex.assert_max_traces(lambda k, s, t: rollout(ENV, policy, k, s, t), n=1)
    run = jax.jit(traced)
    other = batch_reset(ENV, jax.random.key(5), 8, 1, 3)
    first = run(jax.random.key(1), *batch)[0]
    second = run(jax.random.key(2), *other)[0]
    assert not np.array_equal(first.total_reward, second.total_reward)
