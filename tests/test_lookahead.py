"""The unknowns resampled (`jaxvrp.resample_unknown`) and the lookahead policy over them
(`jaxvrp.make_lookahead_policy`): what is known is kept, what is not is redrawn from the
generator's distributions, and no decision depends on the true unknowns."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvrp import (
    ABSENT,
    HIDDEN,
    VRPTW,
    EnvConfig,
    ModelConfig,
    PolicyModel,
    make_earliest_due_feasible,
    make_greedy_policy,
    make_lookahead_policy,
    resample_unknown,
)
from jaxvrp.env.generator import sample_speeds
from jaxvrp.env.resample import driven_legs
from jaxvrp.eval.grid import fixed_instances

# One xdist worker runs this module (pyproject: --dist loadgroup): its module fixtures and
# cached programs are built once, not once per worker.
pytestmark = pytest.mark.xdist_group("lookahead")

# Dynamic requests, a heterogeneous fleet and padded instances in one config.
DYNAMIC = EnvConfig(
    num_customers=8,
    num_vehicles=3,
    dynamic_ratio=0.6,
    speed_factors=(1.0, 0.8, 1.2),
    num_customers_range=(6, 8),
    num_vehicles_range=(2, 3),
)
# Deterministic travel and no requests to come: every future is the true one.
EXACT = EnvConfig(num_customers=8, num_vehicles=2, speed_std=0.0)
BATCH = 8


def _play(env, instances, steps, policy, k2):
    """The states [B] after each of `steps` decisions of `policy`, with (node, was at) per step."""
    state, ts = jax.jit(jax.vmap(lambda i: env.init(i, 2, k2)))(instances)

    @jax.jit
    def decide_and_step(state, ts):
        node = jax.vmap(lambda s, t: policy(None, s, t, None)[0])(state, ts)
        acting = state.vehicle
        was_at = state.vehicle_node[jnp.arange(BATCH), acting]
        state, ts = jax.vmap(env.step)(state, node)
        return state, ts, (acting, was_at, state.vehicle_node[jnp.arange(BATCH), acting])

    states, moves = [], []
    for _ in range(steps):
        state, ts, (acting, was_at, now_at) = decide_and_step(state, ts)
        moves.append((acting, was_at, now_at, state))
        states.append((state, ts))
    return states, moves


@pytest.fixture(scope="module")
def dynamic_states():
    env = VRPTW(DYNAMIC)
    instances = jax.jit(jax.vmap(env.generate))(jax.random.split(jax.random.key(5), BATCH))
    states, moves = _play(env, instances, 14, make_earliest_due_feasible(DYNAMIC), 8)
    return env, states, moves


@functools.cache
def perturbed(env):
    """`_unknowns_perturbed` over a batch of states [B] and keys [B], jitted."""
    return jax.jit(jax.vmap(lambda s, k: _unknowns_perturbed(env, s, k)))


def _unknowns_perturbed(env, state, key):
    """`state` with its true unknowns replaced by other values (undriven legs' speeds,
    hidden customers' attributes, their reveal times still after the clock)."""
    inst = state.instance
    k = jax.random.split(key, 6)
    hidden = state.status == HIDDEN
    present = jnp.concatenate([jnp.ones((1,), bool), state.status != ABSENT])[None, :]
    present = present & (jnp.arange(inst.speed.shape[0]) < inst.num_vehicles)[:, None]
    unknown = present & ~driven_legs(state)  # padding is not unknown: it is not there
    speed = jnp.where(unknown, inst.speed + jax.random.uniform(k[0], inst.speed.shape), inst.speed)
    shift = jax.random.uniform(k[1], hidden.shape[-1:], minval=1.0, maxval=30.0)
    return state.replace(
        instance=inst.replace(
            speed=speed,
            customer_xy=jnp.where(
                hidden[..., None],
                jax.random.uniform(k[2], inst.customer_xy.shape) * 100,
                inst.customer_xy,
            ),
            ready=jnp.where(hidden, inst.ready + shift, inst.ready),
            due=jnp.where(hidden, inst.due + 2 * shift, inst.due),
            service=jnp.where(
                hidden, 10.0 + 20 * jax.random.uniform(k[3], hidden.shape), inst.service
            ),
            has_tw=jnp.where(hidden, ~inst.has_tw, inst.has_tw),
            reveal=jnp.where(hidden, inst.reveal + shift, inst.reveal),
        )
    )


def test_the_state_records_the_legs_each_vehicle_has_driven(dynamic_states):
    env, states, moves = dynamic_states
    visited = np.full((BATCH, DYNAMIC.num_customers), -1)
    returned = np.zeros((BATCH, DYNAMIC.num_vehicles), bool)
    for acting, was_at, now_at, state in moves:
        acting, was_at, now_at = map(np.asarray, (acting, was_at, now_at))
        live = ~np.asarray(state.done) | (now_at != was_at)
        for b in range(BATCH):
            if now_at[b] > 0 and now_at[b] != was_at[b]:
                visited[b, now_at[b] - 1] = acting[b]
            elif now_at[b] == 0 and was_at[b] != 0 and live[b]:
                returned[b, acting[b]] = True
        np.testing.assert_array_equal(state.visited_by, visited)
        np.testing.assert_array_equal(state.returned, returned)
    assert (visited >= 0).any() and returned.any()  # both happen in these episodes


def test_the_speeds_are_the_generators_own_draw():
    key = jax.random.key(11)
    factors = jnp.asarray(DYNAMIC.speed_factors)[:, None]
    noise = jax.random.normal(jax.random.split(key, 10)[7], (3, 9))
    expected = jnp.maximum(factors + 0.2 * noise, 0.1)
    np.testing.assert_array_equal(VRPTW(DYNAMIC).generate(key).speed, expected)
    np.testing.assert_array_equal(sample_speeds(DYNAMIC, jax.random.split(key, 10)[7]), expected)


def test_resample_keeps_what_is_known_and_redraws_the_rest(dynamic_states):
    env, states, _ = dynamic_states
    resample = jax.jit(jax.vmap(lambda s, k: resample_unknown(env, s, k)))
    seen_hidden = 0
    for state, _ in states[2::4]:
        new = resample(state, jax.random.split(jax.random.key(1), BATCH))
        # Everything but the instance unchanged.
        same = jax.tree.map(
            np.array_equal, new.replace(instance=None), state.replace(instance=None)
        )
        assert all(jax.tree.leaves(same))
        inst, old = new.instance, state.instance
        known = np.asarray(jax.vmap(driven_legs)(state))
        n = np.asarray(old.num_customers)
        m = np.asarray(old.num_vehicles)
        present = np.arange(9)[None, None, :] <= n[:, None, None]
        present = present & (np.arange(3)[None, :, None] < m[:, None, None])
        speed, old_speed = np.asarray(inst.speed), np.asarray(old.speed)
        np.testing.assert_array_equal(speed[known], old_speed[known])  # driven legs
        np.testing.assert_array_equal(speed[~present], old_speed[~present])  # padding
        redrawn = present & ~known
        assert np.all(speed[redrawn] != old_speed[redrawn]) and np.all(speed >= 0.1)
        hidden = np.asarray(state.status) == HIDDEN
        for name in ("customer_xy", "ready", "due", "service", "has_tw", "price", "reveal"):
            a, b = np.asarray(getattr(inst, name)), np.asarray(getattr(old, name))
            np.testing.assert_array_equal(a[~hidden], b[~hidden], err_msg=name)
        np.testing.assert_array_equal(inst.depot_xy, old.depot_xy)
        # Hidden customers: drawn from the generator's support, revealed after the clock.
        t = np.asarray(state.time)[:, None] * np.ones_like(hidden)
        xy, ready, due = np.asarray(inst.customer_xy), np.asarray(inst.ready), np.asarray(inst.due)
        service, tw, reveal = (
            np.asarray(inst.service),
            np.asarray(inst.has_tw),
            np.asarray(inst.reveal),
        )
        assert np.all(reveal[hidden] > t[hidden]) and np.all(reveal == np.round(reveal))
        assert np.all(
            (xy[hidden] >= 0) & (xy[hidden] <= 100) & (xy[hidden] == np.round(xy[hidden]))
        )
        assert np.all((service[hidden] >= 10) & (service[hidden] <= 30))
        dist = np.linalg.norm(xy - np.asarray(old.depot_xy)[:, None, :], axis=-1)
        t_max = np.floor(np.maximum(480 - dist - service, 0))
        w = hidden & tw
        assert np.all(ready[w] <= t_max[w]) and np.all(reveal[w] <= ready[w])
        width = due[w] - ready[w]
        assert np.all(((width >= 30) & (width <= 90)) | (due[w] == 480))
        free = hidden & ~tw
        assert np.all(ready[free] == 0) and np.all(due[free] == 480) and np.all(reveal[free] <= 240)
        assert np.all(np.asarray(new.status)[hidden] == HIDDEN)
        seen_hidden += hidden.sum()
    assert seen_hidden > 0


def test_two_states_that_differ_only_in_the_unknowns_resample_alike(dynamic_states):
    env, states, _ = dynamic_states
    resample = jax.jit(jax.vmap(lambda s, k: resample_unknown(env, s, k)))
    for i, (state, _) in enumerate(states[1::3]):
        other = perturbed(env)(state, jax.random.split(jax.random.key(100 + i), BATCH))
        assert not np.array_equal(other.instance.speed, state.instance.speed)
        keys = jax.random.split(jax.random.key(i), BATCH)
        same = jax.tree.map(np.array_equal, resample(state, keys), resample(other, keys))
        assert all(jax.tree.leaves(same))


def test_resampled_speeds_follow_the_speed_distribution(dynamic_states):
    env, states, _ = dynamic_states
    state = jax.tree.map(lambda x: x[0], states[0][0])
    keys = jax.random.split(jax.random.key(2), 3000)
    speeds = jax.jit(jax.vmap(lambda k: resample_unknown(env, state, k).instance.speed))(keys)
    m = int(state.instance.num_vehicles)
    for v in range(m):
        legs = ~np.asarray(driven_legs(state))[v]
        drawn = np.asarray(speeds)[:, v, : int(state.instance.num_customers) + 1][
            :, legs[: int(state.instance.num_customers) + 1]
        ]
        assert abs(drawn.mean() - DYNAMIC.speed_factors[v]) < 0.01
        assert abs(drawn.std() - 0.2) < 0.01


def test_lookahead_rejects_bad_settings():
    env = VRPTW(EXACT)
    rule = make_earliest_due_feasible(EXACT)
    for kwargs, name in [({"scenarios": 0}, "scenarios"), ({"candidates": 0}, "candidates"),
                         ({"depth": 0}, "depth"), ({"scenarios": 2.0}, "scenarios"),
                         ({"candidates": True}, "candidates")]:  # fmt: skip
        with pytest.raises(ValueError, match=name):
            make_lookahead_policy(env, rule, **kwargs)
    state, ts = jax.eval_shape(lambda key: env.reset(key, 1, 8), jax.random.key(0))  # shapes
    with pytest.raises(ValueError, match="depth needs a base policy whose info holds 'value'"):
        jax.eval_shape(
            make_lookahead_policy(env, rule, 2, 2, depth=3), jax.random.key(0), state, ts, None
        )


@pytest.fixture(scope="module")
def exact_episodes():
    """The rule and its lookahead over every valid action on deterministic instances."""
    env = VRPTW(EXACT)
    instances = fixed_instances(EXACT, BATCH, 3)
    rule = make_earliest_due_feasible(EXACT)
    lookahead = make_lookahead_policy(env, rule, scenarios=2, candidates=None)
    from jaxvrp import rollout

    @jax.jit
    def play(instances):
        out = {}
        for name, policy in (("rule", rule), ("lookahead", lookahead)):
            state, ts = jax.vmap(env.init, in_axes=(0, None, None))(instances, 1, 8)
            final, _, traj = rollout(env, policy, jax.random.key(0), state, ts)
            out[name] = (final.total_reward, traj)
        out["action_mask"] = ts.observation.action_mask  # the first decision's
        return out

    return env, instances, play(instances)


def test_lookahead_scores_the_bases_own_episode_and_never_does_worse_without_noise(exact_episodes):
    env, instances, out = exact_episodes
    rule_reward, _ = out["rule"]
    reward, traj = out["lookahead"]
    # The first candidate is the rule's choice; continued by the rule on the true future
    # (no noise, no requests to come) it scores the rule's own episode.
    np.testing.assert_allclose(traj.info["returns"][:, 0, 0], rule_reward, rtol=0, atol=1e-5)
    # Every valid action is a candidate (the depot and each PENDING customer in view).
    np.testing.assert_array_equal(
        np.isfinite(traj.info["returns"][:, 0]).sum(-1), out["action_mask"].sum(-1)
    )
    # The rollout algorithm's improvement, exact when the futures are the true one.
    assert np.all(reward >= rule_reward - 1e-5) and np.any(reward > rule_reward)


def test_lookahead_over_a_learned_policy_ranks_by_its_logits_and_ignores_the_unknowns(
    dynamic_states,
):
    env, states, _ = dynamic_states
    model_env = dataclasses.replace(DYNAMIC, num_customers_range=None, num_vehicles_range=None)
    model = PolicyModel.create(ModelConfig.small(), model_env)
    params = jax.jit(model.init)(jax.random.key(0))
    base = make_greedy_policy(model, params, view="fo")
    rule = make_earliest_due_feasible(DYNAMIC)
    base_decide = jax.jit(  # the base policy's own decision, its info
        lambda keys, state, ts: jax.vmap(base)(keys, state, ts, base.init_carry(state))[1]
    )
    for name, b in (("learned", base), ("rule", rule)):
        policy = make_lookahead_policy(env, b, scenarios=3, candidates=3)
        carry_of = policy.init_carry

        @jax.jit
        def decide(key, state, ts, policy=policy, carry_of=carry_of):
            keys = jax.random.split(key, BATCH)
            return jax.vmap(policy)(keys, state, ts, carry_of(state))[:2]

        for i, (state, ts) in enumerate(states[1:12:3]):
            other = perturbed(env)(state, jax.random.split(jax.random.key(50 + i), BATCH))
            node, info = decide(jax.random.key(i), state, ts)
            node2, info2 = decide(jax.random.key(i), other, ts)
            np.testing.assert_array_equal(node, node2, err_msg=name)
            np.testing.assert_array_equal(info["returns"], info2["returns"], err_msg=name)
            if name == "learned":  # candidates: the base's three most likely, its choice first
                base_info = base_decide(jax.random.split(jax.random.key(0), BATCH), state, ts)
                top = np.argsort(-np.asarray(base_info["logits"]), axis=-1, kind="stable")[:, :3]
                expect = np.take_along_axis(np.asarray(base_info["nodes"]), top, -1)
                ok = (
                    np.take_along_axis(np.asarray(base_info["logits"]), top, -1)
                    > np.finfo(np.float32).min
                )
                np.testing.assert_array_equal(
                    np.where(ok, info["candidates"], 0), np.where(ok, expect, 0)
                )
