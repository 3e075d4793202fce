"""The rolling-horizon baseline (PyVRP re-plans at every decision, `jaxvrp.eval.rolling`)."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("pyvrp")

from conftest import make_instance

from jaxvrp import VRPTW, EnvConfig, batch_reset, make_nearest_feasible, rollout
from jaxvrp.env.rollout import episode_outcomes
from jaxvrp.eval import ROLLING, View, sweep_instances
from jaxvrp.eval.rolling import RollingHorizonPolicy, replan_stats, reset_replan_stats

# One xdist worker runs this module (pyproject: --dist loadgroup): its module fixtures and
# cached programs are built once, not once per worker.
pytestmark = pytest.mark.xdist_group("rolling")

# One vehicle at the depot (50, 50). Customer 1 is near (10 km) but opens only at 100;
# customer 2 is 30 km away and due at 40. Both are served only by going to 2 first
# (arrive 30, leave 40, reach 1 at 71.6, wait to 100); going to 1 first waits there until
# 100 and lets 2 expire. Customer 3 is far off with a late window (served last either way).
TWO = EnvConfig(num_customers=3, num_vehicles=1, speed_std=0.0)


def two_windows():
    return make_instance(
        TWO,
        depot=[50, 50],
        customers=[[60, 50], [50, 80], [90, 90]],
        ready=[100, 0, 200],
        due=[130, 40, 400],
        service=[10, 10, 10],
        reveal=[0, 0, 0],
    )


@functools.cache
def episodes():
    """Two episodes of the hand-made instance in one batch, k2 = 3 (every customer in
    view, the FO view) and k2 = 1 (the nearest only)."""
    env = VRPTW(TWO)
    policy = RollingHorizonPolicy(TWO, view="po", time_limit=1.0, max_iterations=50)

    @jax.jit
    def play(key, instance):
        instances = jax.tree.map(lambda x: jnp.stack([x, x]), instance)
        states, timesteps = jax.vmap(env.init)(instances, jnp.array([0, 0]), jnp.array([3, 1]))
        return rollout(env, policy, key, states, timesteps)

    final, _, traj = play(jax.random.key(0), two_windows())
    return jax.device_get((final, traj))


def test_rolling_horizon_plans_ahead_where_the_nearest_rule_does_not():
    final, traj = episodes()
    assert traj.action[0, 0] == 2, "the re-plan should start with the urgent far customer"
    assert float(final.total_reward[0]) == 3.0 and not traj.invalid_action[0].any()
    env = VRPTW(TWO)
    # The FO variant re-plans on observe_full: the same plan as the full PO view.
    fo = RollingHorizonPolicy(TWO, view="fo", time_limit=1.0, max_iterations=50)

    @jax.jit
    def first_choices(instance):  # the rule's and the FO re-plan's, at the start
        state, ts = env.init(instance, 0, 3)
        return make_nearest_feasible(TWO)(None, state, ts, None)[0], fo(None, state, ts)[0]

    node, planned = first_choices(two_windows())
    assert int(node) == 1  # the rule the re-plan beats here
    assert int(planned) == 2


def test_rolling_horizon_po_view_plans_only_what_the_vehicle_sees():
    """With k2 = 1 the vehicle sees only customer 1 (the nearest): its plan holds that one
    customer, so it goes there although the full-view plan would not."""
    final, traj = episodes()
    assert traj.action[1, 0] == 1
    assert not traj.invalid_action[1].any()


def test_rolling_horizon_in_a_batch_is_valid_and_reproducible():
    """A vmapped batch through the shared rollout: every action valid, the episodes end,
    and with an iteration limit two runs agree exactly (re-plans counted)."""
    cfg = EnvConfig(num_customers=8, num_vehicles=2, dynamic_ratio=0.3)
    env = VRPTW(cfg)
    policy = RollingHorizonPolicy(cfg, view="po", time_limit=1.0, max_iterations=30)
    states, timesteps = batch_reset(env, jax.random.key(1), 4, 1, 5)
    run = jax.jit(lambda k, s, t: episode_outcomes(*rollout(env, policy, k, s, t)[::2]))
    reset_replan_stats()
    first = jax.device_get(run(jax.random.key(2), states, timesteps))
    stats = replan_stats()
    again = jax.device_get(run(jax.random.key(3), states, timesteps))
    assert first["invalid"].sum() == 0 and np.all(first["decisions"] > 0)
    np.testing.assert_array_equal(first["reward"], again["reward"])
    assert 0 < stats["replans"] <= first["decisions"].sum()


def test_rolling_horizon_joins_the_sweep_and_is_cached(tmp_path):
    cfg = EnvConfig(num_customers=6, num_vehicles=2)
    instances = jax.vmap(VRPTW(cfg).generate)(jax.random.split(jax.random.key(5), 3))
    policy = RollingHorizonPolicy(cfg, view="po", time_limit=1.0, max_iterations=20)
    views = [View("full", 1, 6), View("k2", 1, 3)]
    run = functools.partial(
        sweep_instances, "tiny", cfg, instances, [], None, baselines=False, rolling=policy,
        rolling_views=views, cache_dir=tmp_path, progress=False,
    )  # fmt: skip
    first, second = run(), run()
    rows = [r for r in first.rows if r["method"] == ROLLING]
    assert [(r["k1"], r["k2"]) for r in rows] == [(1, 6), (1, 3)]
    files = sorted(tmp_path.glob("rolling_*po_k*.npz"))
    assert len(files) == 2
    for f in files:  # each re-plan on the episode's view: its first stops are all valid
        with np.load(f) as data:
            assert data["invalid"].sum() == 0 and data["decisions"].sum() > 0
    assert [t.get("cached") for t in second.timings] == [True]
    for key, rewards in first.rewards.items():
        np.testing.assert_array_equal(second.rewards[key], rewards)
    fo = dataclasses.replace(policy, view="fo")  # an FO plan at a PO view: refused
    with pytest.raises(ValueError, match="view='po'"):
        sweep_instances("tiny", cfg, instances, [], None, baselines=False, rolling=fo,
                        rolling_views=views, progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="time_limit"):
        RollingHorizonPolicy(cfg, time_limit=0)
    with pytest.raises(ValueError, match="view"):
        RollingHorizonPolicy(cfg, view="full")


def test_padded_instances_plan_and_replay_as_the_unpadded_ones():
    """The PyVRP paths read only what belongs to an instance: the rolling horizon (both
    views) and the hindsight reference score padded instances exactly as unpadded."""
    from jaxvrp import pad_instance
    from jaxvrp.eval.hindsight import hindsight_reference

    small, big = (
        EnvConfig(num_customers=6, num_vehicles=2),
        EnvConfig(num_customers=8, num_vehicles=3),
    )
    plain = jax.jit(jax.vmap(VRPTW(small).generate))(jax.random.split(jax.random.key(9), 3))
    padded = jax.jit(jax.vmap(lambda x: pad_instance(x, 8, 3, fill=3.0)))(plain)
    scores = []
    for cfg, inst in ((small, plain), (big, padded)):
        env = VRPTW(cfg)

        @jax.jit
        def rewards(inst, env=env, cfg=cfg):  # both views' episodes in one program
            states, timesteps = jax.vmap(env.init)(inst, jnp.full(3, 1), jnp.full(3, 3))
            row = []
            for view in ("po", "fo"):
                policy = RollingHorizonPolicy(cfg, view=view, time_limit=1.0, max_iterations=20)
                episodes = rollout(env, policy, jax.random.key(0), states, timesteps)[::2]
                row.append(episode_outcomes(*episodes)["reward"])
            return row

        row = [np.asarray(r) for r in rewards(inst)]
        row.append(hindsight_reference(cfg, inst, 0.05, progress=False)["reward"])
        scores.append(row)
    for a, b in zip(*scores, strict=True):
        np.testing.assert_array_equal(a, b)
