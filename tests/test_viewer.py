"""Tests of the episode viewer: schedule replay on a hand-built episode, agreement with
the environment on random episodes, and the pictures themselves (matplotlib only)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.constants import EXPIRED, LATE, SERVED
from jaxvrp.env.dynamics import VRPTW
from jaxvrp.env.heuristics import heuristic_policies
from jaxvrp.env.rollout import batch_reset, rollout
from jaxvrp.env.types import Instance
from jaxvrp.env.viewer import (
    episode_schedule,
    render_episode,
    save_episode_png,
    schedule_status,
    take_instance,
)

# Tiny episode, every speed 1 km/min (travel time = distance), depot at (0, 0):
#   c1 (node 1) at (3, 4): window [10, 50], service 5      dist depot-c1 = 5
#   c2 (node 2) at (6, 8): no window [0, 100], service 7, revealed at t = 25
#                                                           dist depot-c2 = 10
#   c3 (node 3) at (8, 6): window [0, 8], service 4        dist depot-c3 = 10
TINY_CONFIG = EnvConfig(num_customers=3, num_vehicles=2, horizon=100.0, dynamic_ratio=0.5)
TINY_ACTIONS = (1, 3, 0, 2, 0, 0, 0, 2)


def tiny_instance() -> Instance:
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return Instance(
        depot_xy=f32([0.0, 0.0]),
        customer_xy=f32([[3.0, 4.0], [6.0, 8.0], [8.0, 6.0]]),
        ready=f32([10.0, 0.0, 0.0]),
        due=f32([50.0, 100.0, 8.0]),
        service=f32([5.0, 7.0, 4.0]),
        has_tw=jnp.asarray([True, False, True]),
        price=f32([1.0, 1.0, 1.0]),
        reveal=f32([0.0, 25.0, 0.0]),
        speed=jnp.ones((2, 4), jnp.float32),
    )


def replay_policy(actions):
    """A policy that plays `actions[step_count]` (the last one once they run out)."""
    table = jnp.asarray(actions, jnp.int32)

    def policy(key, state, timestep, carry):
        del key, timestep
        return table[jnp.minimum(state.step_count, len(actions) - 1)], {}, carry

    return policy


def run_batch(env, policy, state, timestep, seed=0, num_steps=None):
    run = jax.jit(lambda k, s, ts: rollout(env, policy, k, s, ts, num_steps=num_steps))
    return run(jax.random.key(seed), state, timestep)


def tiny_episode():
    env = VRPTW(TINY_CONFIG)
    state, timestep = env.init(tiny_instance(), 1, 3)
    batch = lambda tree: jax.tree.map(lambda x: x[None], tree)  # noqa: E731
    # Two extra steps past the end: they are no-ops (valid = False) the replay skips.
    final, _, traj = run_batch(
        env, replay_policy(TINY_ACTIONS), batch(state), batch(timestep), num_steps=10
    )
    return take_instance(final, 0), take_instance(traj, 0)


def random_episode(config, policy_name, seed):
    env = VRPTW(config)
    state, timestep = batch_reset(env, jax.random.key(seed), 1, config.K1, config.K2)
    policy = heuristic_policies(config)[policy_name]
    final, _, traj = run_batch(env, policy, state, timestep, seed=seed)
    return take_instance(state.instance, 0), take_instance(final, 0), take_instance(traj, 0)


def test_schedule_of_hand_built_episode_matches_hand_computation():
    final, traj = tiny_episode()
    legs = episode_schedule(TINY_CONFIG, tiny_instance(), traj)
    got = [
        (leg.vehicle, leg.from_node, leg.to_node, leg.depart, leg.arrival, leg.start, leg.end,
         leg.outcome, leg.invalid)
        for leg in legs
    ]  # fmt: skip
    expected = [
        # t=0, v0 (tie, lowest index) -> c1: arrive 0+5 = 5 <= due 50; waits for ready 10;
        # service 10..15.
        (0, 0, 1, 0.0, 5.0, 10.0, 15.0, "served", False),
        # t=0, v1 -> c3: arrive 0+10 = 10 > due 8: late, free at 10.
        (1, 0, 3, 0.0, 10.0, 10.0, 10.0, "late", False),
        # t=10 (v1 free before v0's 15), v1 at c3 -> depot: 10 + 10 = 20.
        (1, 3, 0, 10.0, 20.0, 20.0, 20.0, "return", False),
        # t=15, v0 picks c2, still hidden (reveal 25): invalid, executed as the depot;
        # from c1: 15 + 5 = 20.
        (0, 1, 0, 15.0, 20.0, 20.0, 20.0, "return", True),
        # t=20, both free at 20, v0 first; at the depot, chooses the depot while c2 is
        # hidden: waits until its reveal at 25. Then v1 the same.
        (0, 0, 0, 20.0, 20.0, 20.0, 25.0, "wait", False),
        (1, 0, 0, 20.0, 20.0, 20.0, 25.0, "wait", False),
        # t=25, v0 again depot at the depot, nothing hidden any more: finished.
        (0, 0, 0, 25.0, 25.0, 25.0, 25.0, "finish", False),
        # t=25, v1 -> c2 (no window): arrive 25 + 10 = 35, service 35..42; nothing is
        # left open, so the episode ends.
        (1, 0, 2, 25.0, 35.0, 35.0, 42.0, "served", False),
    ]
    assert got == expected
    assert [leg.step for leg in legs] == list(range(8))
    assert [leg.action for leg in legs] == list(TINY_ACTIONS)
    assert bool(final.done)
    np.testing.assert_array_equal(final.status, [SERVED, SERVED, LATE])


def test_schedule_of_hand_built_episode_agrees_with_final_status():
    final, traj = tiny_episode()
    legs = episode_schedule(TINY_CONFIG, tiny_instance(), traj)
    np.testing.assert_array_equal(schedule_status(TINY_CONFIG, legs), final.status)


@pytest.mark.parametrize("policy_name", ["random", "nearest_feasible", "earliest_due_feasible"])
@pytest.mark.parametrize("seed", [0, 1])
def test_schedule_agrees_with_env_on_random_episodes(policy_name, seed):
    config = EnvConfig(num_customers=20, num_vehicles=4, dynamic_ratio=0.3)
    instance, final, traj = random_episode(config, policy_name, seed)
    legs = episode_schedule(config, instance, traj)
    assert len(legs) == int(np.sum(traj.valid)) == int(final.step_count)
    # Every served / late leg is the customer's final status; the rest expired.
    np.testing.assert_array_equal(schedule_status(config, legs), final.status)
    visited = [leg.to_node for leg in legs if leg.outcome in ("served", "late")]
    assert len(visited) == len(set(visited))
    # A vehicle's next decision happens when its previous leg frees it (the clock is
    # then at the vehicle's availability), and legs are ordered in time.
    last_end: dict[int, float] = {}
    for leg in legs:
        if leg.vehicle in last_end:
            assert leg.depart == pytest.approx(last_end[leg.vehicle], abs=1e-4)
        assert leg.depart <= leg.arrival <= leg.start <= leg.end
        last_end[leg.vehicle] = leg.end
    # The env's final node of each vehicle is where its last move ended.
    for v in range(config.num_vehicles):
        moves = [leg for leg in legs if leg.vehicle == v]
        node = moves[-1].to_node if moves else 0
        assert node == int(final.vehicle_node[v])


def test_schedule_rejects_a_batched_trajectory():
    config = EnvConfig(num_customers=5, num_vehicles=2)
    env = VRPTW(config)
    state, timestep = batch_reset(env, jax.random.key(0), 2, 1, 5)
    _, _, traj = run_batch(env, heuristic_policies(config)["random"], state, timestep)
    with pytest.raises(ValueError, match="take_instance"):
        episode_schedule(config, take_instance(state.instance, 0), traj)


def test_render_and_save_a_random_episode(tmp_path):
    pytest.importorskip("matplotlib")
    config = EnvConfig(num_customers=20, num_vehicles=4, dynamic_ratio=0.3)
    instance, final, traj = random_episode(config, "random", 3)
    fig = render_episode(config, instance, traj, final.status, title="random N=20")
    assert len(fig.axes) == 2
    assert "random N=20" in fig._suptitle.get_text()
    # the map's markers: every customer at its position, by its final status
    status = np.asarray(final.status)
    xy = np.asarray(instance.customer_xy)
    drawn = [np.asarray(c.get_offsets()) for c in fig.axes[0].collections]
    for code in (SERVED, LATE):
        if (status == code).any():
            assert any(
                d.shape == xy[status == code].shape and np.allclose(d, xy[status == code])
                for d in drawn
            ), code
    path = save_episode_png(tmp_path / "episode.png", config, instance, traj, final.status)
    assert path == tmp_path / "episode.png"
    import matplotlib.image

    pixels = matplotlib.image.imread(path)
    assert pixels.ndim == 3 and pixels.shape[1] > pixels.shape[0]  # the wide figure
    assert pixels[..., :3].std() > 0.05  # drawn on, not a blank canvas


def test_render_the_hand_built_episode(tmp_path):
    pytest.importorskip("matplotlib")
    final, traj = tiny_episode()
    path = save_episode_png(tmp_path / "tiny.png", TINY_CONFIG, tiny_instance(), traj, final.status)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # What the map draws is the hand-computed schedule: v0 depot -> c1 (3, 4) -> depot
    # (its invalid choice), v1 depot -> c3 (8, 6) -> depot -> c2 (6, 8); c1 and c2
    # served, c3 late, c2 (reveal 25) ringed as a dynamic request.
    fig = render_episode(TINY_CONFIG, tiny_instance(), traj, final.status)
    ax = fig.axes[0]
    routes = [np.asarray(line.get_xydata()).tolist() for line in ax.lines]
    assert routes == [[[0, 0], [3, 4], [0, 0]], [[0, 0], [8, 6], [0, 0], [6, 8]]]
    markers = [np.asarray(c.get_offsets()).tolist() for c in ax.collections]
    assert markers[:3] == [[[3, 4], [6, 8]], [[8, 6]], [[6, 8]]]  # served, late, dynamic
    assert "served 2, late 1, expired 0  |  total reward 1" in fig._suptitle.get_text()
    # An expired customer is drawn like any other (status still pending counts as expired).
    status = np.asarray(final.status).copy()
    status[1] = EXPIRED
    assert len(render_episode(TINY_CONFIG, tiny_instance(), traj, status).axes) == 2
