"""Property tests (hypothesis) of the environment's invariants over random episodes.

Every example runs a small batch of episodes through `jaxvrp.env.rollout.rollout` with a
probing policy: mostly `jaxvrp.random_policy`, sometimes the depot, sometimes a node
outside the action mask (a customer outside the view, -1, N+1, N+5). At each decision
the policy also steps the same state with the depot and records the result, to compare
with what the chosen node gave. The invariants are then checked in NumPy on the
trajectory. Two fixed configurations (static, dynamic), each compiled once per module;
hypothesis draws the seed, per-instance (k1, k2), the policy's mix, the instances'
dynamic ratio and whether their times lie on a coarse grid (boundary ties).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxvrp import (
    EXPIRED,
    HIDDEN,
    LATE,
    PENDING,
    SERVED,
    VRPTW,
    EnvConfig,
    Instance,
    random_policy,
    rollout,
)

# One xdist worker runs this module (pyproject: --dist loadgroup): its module fixtures and
# cached programs are built once, not once per worker.
pytestmark = pytest.mark.xdist_group("properties")

BATCH = 4
CONFIGS = {
    "static": EnvConfig(num_customers=8, num_vehicles=3),
    "dynamic": EnvConfig(
        num_customers=10,
        num_vehicles=3,
        dynamic_ratio=0.5,
        max_k2=6,
        speed_factors=(0.6, 1.0, 1.5),
    ),
}
PROPERTY_SETTINGS = settings(
    max_examples=25,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
TERMINAL = (SERVED, LATE, EXPIRED)
ALLOWED_TRANSITIONS = {
    (HIDDEN, PENDING),
    (HIDDEN, EXPIRED),  # revealed and expired in one advance, or left at the end
    (PENDING, SERVED),
    (PENDING, LATE),
    (PENDING, EXPIRED),
}


def make_probe_policy(env: VRPTW):
    """random_policy, except with probability p_bad a node outside the mask and with
    probability p_depot the depot; carry = (p_bad, p_depot). Records the state (without
    the instance), whether the node lies outside the mask, and the state, observation
    and reward that stepping the depot instead would give."""
    n = env.config.num_customers
    candidates = jnp.concatenate([jnp.arange(1, n + 1), jnp.array([-1, n + 1, n + 5])])

    def policy(key, state, timestep, carry):
        p_bad, p_depot = carry
        k_mode, k_rand, k_bad = jax.random.split(key, 3)
        obs = timestep.observation
        random_node, _, _ = random_policy(k_rand, state, timestep)
        in_view = jnp.zeros((n + 1,), bool).at[obs.customer_nodes].max(obs.customer_mask)
        out = jnp.concatenate([~in_view[1:], jnp.ones((3,), bool)])
        bad_node = candidates[jax.random.categorical(k_bad, jnp.where(out, 0.0, -jnp.inf))]
        u = jax.random.uniform(k_mode)
        node = jnp.where(u < p_bad, bad_node, jnp.where(u < p_bad + p_depot, 0, random_node))
        node = node.astype(jnp.int32)
        observed = jnp.any((obs.customer_nodes == node) & obs.customer_mask)
        outside = (node != 0) & ~observed

        depot_state, depot_ts = env.step(state, jnp.int32(0))
        info = {
            "state": state.replace(instance=None),
            "outside": outside,
            # What stepping the depot from this state gives; the test compares it with
            # what rollout's own step of `node` gave (the next decision's state).
            "depot": (depot_state.replace(instance=None), depot_ts.observation),
            "depot_reward": depot_ts.reward,
        }
        return node, info, carry

    return policy


@dataclasses.dataclass(frozen=True)
class Compiled:
    env: VRPTW
    run: Any


@functools.cache
def compiled(name: str) -> Compiled:
    """The jitted batched episode runner of one configuration."""
    env = VRPTW(CONFIGS[name])
    policy = make_probe_policy(env)

    def run(instances, k1, k2, p_bad, p_depot, key):
        state, timestep = jax.vmap(env.init)(instances, k1, k2)
        final_state, final_ts, trajectory = rollout(
            env, policy, key, state, timestep, (p_bad, p_depot), record_observations=True
        )
        return state, timestep, final_state, final_ts, trajectory

    return Compiled(env=env, run=jax.jit(run))


def sample_instance(
    rng: np.random.Generator, config: EnvConfig, dynamic_ratio: float, coarse: bool
) -> Instance:
    """One instance in NumPy (the generator's own distributions are tested in
    test_generator.py; sampling here lets hypothesis vary the dynamic ratio without a
    compile per value). `coarse`: every time on a 5-minute grid (customers on one line
    at multiples of 10 km, speeds 0.5, 1 or 2), so arrivals hit due times and vehicles
    hit the horizon exactly."""
    n, m, h, v = config.num_customers, config.num_vehicles, config.horizon, config.mean_speed
    has_tw = rng.random(n) < rng.choice(config.p_tw_choices)
    if coarse:
        depot = np.array([10 * rng.integers(0, 11), 50])
        xy = np.stack([10 * rng.integers(0, 11, n), np.full(n, 50)], axis=1)
        service = 20 * rng.integers(0, 12, n)
        ready = np.where(has_tw, 10 * rng.integers(0, 40, n), 0)
        due = np.where(has_tw, np.minimum(ready + 5 * rng.integers(0, 13, n), h), h)
        speed = rng.choice([0.5, 1.0, 2.0], size=(m, n + 1))
    else:
        depot = rng.integers(0, 101, 2)
        xy = rng.integers(0, 101, (n, 2))
        service = rng.integers(10, 31, n)
        t_max = h - np.hypot(*(xy - depot).T) / v - service
        ready = np.where(has_tw, rng.integers(0, np.floor(np.maximum(t_max, 0)).astype(int) + 1), 0)
        due = np.where(has_tw, np.minimum(ready + rng.integers(30, 91, n), h), h)
        mean = v * np.asarray(config.fleet_factors)[:, None]
        speed = np.maximum(rng.normal(mean, 0.2, (m, n + 1)), 0.1 * v)
    reveal_hi = np.where(has_tw, np.floor(ready), np.floor(h / 2))
    reveal = np.where(rng.random(n) < dynamic_ratio, rng.integers(0, reveal_hi.astype(int) + 1), 0)
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    return Instance(
        depot_xy=f32(depot),
        customer_xy=f32(xy),
        ready=f32(ready),
        due=f32(due),
        service=f32(service),
        has_tw=has_tw,
        price=f32(np.full(n, config.price)),
        reveal=f32(reveal),
        speed=f32(speed),
    )


@st.composite
def episodes(draw, names=tuple(CONFIGS)):
    """(config name, seed, k1 [B], k2 [B], p_bad, p_depot, dynamic ratio, coarse)."""
    name = draw(st.sampled_from(names))
    cfg = CONFIGS[name]
    k1 = draw(st.lists(st.integers(0, cfg.K1), min_size=BATCH, max_size=BATCH))
    k2 = draw(st.lists(st.integers(1, cfg.K2), min_size=BATCH, max_size=BATCH))
    p_bad = draw(st.sampled_from([0.0, 0.1, 0.3]))
    p_depot = draw(st.sampled_from([0.0, 0.2, 0.6, 1.0 - p_bad]))
    # A static configuration's max_steps (2N + M) assumes no dynamic request.
    ratios = [0.25, 0.5, 1.0] if cfg.dynamic_ratio > 0 else [0.0]
    dynamic_ratio = draw(st.sampled_from(ratios))
    coarse = draw(st.booleans())
    seed = draw(st.integers(0, 2**31 - 1))
    return name, seed, tuple(k1), tuple(k2), p_bad, p_depot, dynamic_ratio, coarse


@functools.lru_cache(maxsize=64)
def simulate(episode):
    """Runs BATCH episodes; returns (config, init state, init timestep, final state,
    final timestep, trajectory), all NumPy."""
    name, seed, k1, k2, p_bad, p_depot, dynamic_ratio, coarse = episode
    fns = compiled(name)
    rng = np.random.default_rng(seed)
    config = fns.env.config
    instances = [sample_instance(rng, config, dynamic_ratio, coarse) for _ in range(BATCH)]
    out = fns.run(
        jax.tree.map(lambda *xs: np.stack(xs), *instances),
        np.asarray(k1, np.int32),
        np.asarray(k2, np.int32),
        np.full((BATCH,), p_bad, np.float32),
        np.full((BATCH,), p_depot, np.float32),
        jax.random.key(seed),
    )
    init_state, init_ts, final_state, final_ts, traj = jax.device_get(out)
    chex.assert_shape(traj.action, (BATCH, fns.env.max_steps))
    chex.assert_tree_all_finite((traj.observation, traj.reward, final_state.total_reward))
    return config, init_state, init_ts, final_state, final_ts, traj


def live_length(traj, b: int) -> int:
    """Number of live decisions of episode b; `valid` must be a prefix."""
    valid = traj.valid[b]
    length = int(valid.sum())
    assert valid[:length].all() and not valid[length:].any(), "valid is not a prefix"
    return length


def status_sequence(traj, final_state, b: int) -> np.ndarray:
    """[L+1, N]: the status before each live decision, then the final status."""
    length = live_length(traj, b)
    return np.concatenate([traj.info["state"].status[b, :length], final_state.status[b][None]])


@PROPERTY_SETTINGS
@given(episodes())
def test_total_reward_is_served_price_minus_late_and_expired_penalties(episode):
    cfg, init_state, init_ts, final_state, final_ts, traj = simulate(episode)
    for b in range(BATCH):
        status = final_state.status[b]
        price = final_state.instance.price[b]
        expected = (
            price[status == SERVED].sum() - cfg.penalty * np.isin(status, (LATE, EXPIRED)).sum()
        )
        np.testing.assert_allclose(final_state.total_reward[b], expected, rtol=1e-6, atol=1e-5)
        summed = init_ts.reward[b] + traj.reward[b].sum()
        np.testing.assert_allclose(final_state.total_reward[b], summed, rtol=1e-6, atol=1e-5)
        # rule 5's bounds on what the environment reports
        total = float(final_state.total_reward[b])
        assert -cfg.num_customers * cfg.penalty - 1e-4 <= total <= float(price.sum()) + 1e-4
        assert not traj.reward[b][~traj.valid[b]].any(), "reward after the end"


@PROPERTY_SETTINGS
@given(episodes())
def test_each_customer_is_resolved_exactly_once(episode):
    cfg, init_state, init_ts, final_state, final_ts, traj = simulate(episode)
    for b in range(BATCH):
        seq = status_sequence(traj, final_state, b)
        np.testing.assert_array_equal(seq[0], init_state.status[b])
        for t in range(len(seq) - 1):
            for j in np.flatnonzero(seq[t] != seq[t + 1]):
                move = (int(seq[t, j]), int(seq[t + 1, j]))
                assert move in ALLOWED_TRANSITIONS, f"episode {b} decision {t} customer {j}: {move}"
        resolutions = (np.isin(seq[1:], TERMINAL) & ~np.isin(seq[:-1], TERMINAL)).sum(axis=0)
        resolutions += np.isin(seq[0], TERMINAL)  # resolved by init's advance
        np.testing.assert_array_equal(resolutions, 1)
        assert np.isin(final_state.status[b], TERMINAL).all(), "HIDDEN or PENDING at the end"


@PROPERTY_SETTINGS
@given(episodes())
def test_clock_never_decreases(episode):
    cfg, init_state, init_ts, final_state, final_ts, traj = simulate(episode)
    for b in range(BATCH):
        clock = np.concatenate([[init_state.time[b]], traj.time[b], [final_state.time[b]]])
        assert (np.diff(clock) >= 0).all(), clock
        length = live_length(traj, b)
        # After the end the clock keeps its last value.
        assert (traj.time[b, length:] == final_state.time[b]).all()


@PROPERTY_SETTINGS
@given(episodes())
def test_no_customer_is_visited_before_its_reveal_time(episode):
    cfg, init_state, init_ts, final_state, final_ts, traj = simulate(episode)
    reveal = final_state.instance.reveal
    for b in range(BATCH):
        seq = status_sequence(traj, final_state, b)
        visited = np.isin(seq[1:], (SERVED, LATE)) & ~np.isin(seq[:-1], (SERVED, LATE))
        for t, j in zip(*np.nonzero(visited), strict=True):
            assert traj.time[b, t] >= reveal[b, j], f"episode {b}: customer {j} at {t}"
            assert seq[t, j] == PENDING
            assert traj.action[b, t] == j + 1 and not traj.info["outside"][b, t]
        assert (visited.sum(axis=1) <= 1).all(), "two visits in one decision"


@PROPERTY_SETTINGS
@given(episodes())
def test_action_outside_the_mask_is_flagged_and_executed_as_depot(episode):
    cfg, init_state, init_ts, final_state, final_ts, traj = simulate(episode)
    for b in range(BATCH):
        length = live_length(traj, b)
        outside = traj.info["outside"][b]
        np.testing.assert_array_equal(traj.invalid_action[b, :length], outside[:length])
        assert not traj.invalid_action[b, length:].any(), "flag raised after the end"
        after = jax.tree.map(  # (state, observation) before each later decision
            lambda x: x[b, 1 : length + 1],  # noqa: B023
            (traj.info["state"], traj.observation),
        )
        end = (final_state.replace(instance=None), final_ts.observation)
        for t in np.flatnonzero(outside[:length]):
            # What executing the node gave: the next decision's record, or the end.
            if t + 1 < length:
                got = jax.tree.map(lambda x: x[t], after)  # noqa: B023
            else:
                got = jax.tree.map(lambda x: x[b], end)  # noqa: B023
            want = jax.tree.map(lambda x: x[b, t], traj.info["depot"])  # noqa: B023
            chex.assert_trees_all_equal(got, want, custom_message=f"episode {b} decision {t}")
            assert traj.reward[b, t] == traj.info["depot_reward"][b, t]


def test_probe_policy_actually_takes_actions_outside_the_mask():
    cfg, *_, traj = simulate(("dynamic", 5, (1, 2, 0, 1), (1, 3, 6, 2), 0.3, 0.2, 0.5, False))
    assert (traj.info["outside"] & traj.valid).sum() > 5
    assert (traj.invalid_action & traj.valid).sum() > 5


@PROPERTY_SETTINGS
@given(episodes())
def test_episode_ends_within_max_steps(episode):
    cfg, init_state, init_ts, final_state, final_ts, traj = simulate(episode)
    n, m = cfg.num_customers, cfg.num_vehicles
    assert cfg.max_steps == (2 * n + m * (n + 1) if cfg.dynamic_ratio > 0 else 2 * n + m)
    assert traj.valid.shape[1] == cfg.max_steps
    # every episode ended within the scan's max_steps iterations (the scan has no more)
    assert final_ts.done.all() and final_state.done.all()
    np.testing.assert_array_equal(final_state.step_count, traj.valid.sum(axis=1))


@settings(max_examples=10, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), name=st.sampled_from(tuple(CONFIGS)))
def test_pure_random_and_always_depot_policies_end_within_max_steps(seed, name):
    cfg = CONFIGS[name]
    ratio = 1.0 if cfg.dynamic_ratio > 0 else 0.0  # the most reveal times
    for p_depot in (0.0, 1.0):
        _, _, _, final_state, final_ts, traj = simulate(
            (name, seed, (cfg.K1,) * BATCH, (cfg.K2,) * BATCH, 0.0, p_depot, ratio, False)
        )
        assert final_ts.done.all()  # ended within the scan's max_steps iterations
        assert (traj.valid.sum(axis=1) >= 1).all()  # and took at least one decision


def _sort_keys(dx: np.ndarray, dy: np.ndarray, ids: np.ndarray) -> list[tuple[float, int]]:
    return list(zip((dx * dx + dy * dy).tolist(), ids.tolist(), strict=True))


@PROPERTY_SETTINGS
@given(episodes())
def test_observation_holds_the_nearest_pending_customers_sorted_by_distance(episode):
    cfg, init_state, init_ts, final_state, final_ts, traj = simulate(episode)
    n = cfg.num_customers
    obs = traj.observation
    xy = final_state.instance.customer_xy
    for b in range(BATCH):
        k2 = int(init_state.k2[b])
        for t in range(live_length(traj, b)):
            status = traj.info["state"].status[b, t]
            mask, nodes = obs.customer_mask[b, t], obs.customer_nodes[b, t]
            feats = obs.customer_features[b, t]
            where = f"episode {b} decision {t}"
            filled = int(mask.sum())
            pending = np.flatnonzero(status == PENDING)
            assert filled == min(k2, len(pending)), where
            assert mask[:filled].all() and not mask[filled:].any(), where
            assert (nodes[filled:] == 0).all() and not feats[filled:].any(), where
            np.testing.assert_array_equal(obs.action_mask[b, t], np.concatenate([[True], mask]))
            ids = nodes[:filled] - 1
            assert ((ids >= 0) & (ids < n)).all(), where
            assert (status[ids] == PENDING).all(), f"{where}: a non-PENDING customer observed"
            here = obs.self_features[b, t, :2]
            rel = xy[b] - here
            np.testing.assert_allclose(feats[:filled, :2], rel[ids], atol=1e-5)
            np.testing.assert_allclose(
                feats[:filled, 2], np.hypot(rel[ids, 0], rel[ids, 1]), rtol=1e-5, atol=1e-4
            )
            assert (np.diff(feats[:filled, 2]) >= 0).all(), f"{where}: not sorted"
            keys = _sort_keys(rel[:, 0], rel[:, 1], np.arange(n))
            expected = sorted((keys[j], j) for j in pending)[:k2]
            assert ids.tolist() == [j for _, j in expected], f"{where}: not the k2 nearest"


@PROPERTY_SETTINGS
@given(episodes())
def test_observed_vehicles_exclude_the_acting_vehicle(episode):
    cfg, init_state, init_ts, final_state, final_ts, traj = simulate(episode)
    m = cfg.num_vehicles
    obs = traj.observation
    xy, depot = final_state.instance.customer_xy, final_state.instance.depot_xy
    for b in range(BATCH):
        k1 = int(init_state.k1[b])
        for t in range(live_length(traj, b)):
            mask, ids = obs.vehicle_mask[b, t], obs.vehicle_ids[b, t]
            feats = obs.vehicle_features[b, t]
            where = f"episode {b} decision {t}"
            acting = traj.vehicle[b, t]
            assert obs.vehicle[b, t] == acting, where
            filled = int(mask.sum())
            assert filled == min(k1, m - 1), where
            assert mask[:filled].all() and not mask[filled:].any(), where
            seen = ids[:filled]
            assert acting not in seen.tolist(), f"{where}: acting vehicle {acting} in {seen}"
            assert len(set(seen.tolist())) == filled and ((seen >= 0) & (seen < m)).all()
            assert (ids[filled:] == 0).all() and not feats[filled:].any(), where
            keys = _sort_keys(feats[:filled, 0], feats[:filled, 1], seen)
            assert keys == sorted(keys), f"{where}: vehicles not nearest first"
            node_xy = np.concatenate([depot[b][None], xy[b]])[traj.info["state"].vehicle_node[b, t]]
            rel = node_xy - node_xy[acting]
            np.testing.assert_allclose(feats[:filled, :2], rel[seen], atol=1e-5)
            others = [u for u in range(m) if u != acting]
            nearest = sorted(others, key=lambda u: (rel[u, 0] ** 2 + rel[u, 1] ** 2, u))[:k1]
            assert seen.tolist() == nearest, f"{where}: not the k1 nearest vehicles"


# ------------------------------------------------------------------ instance files


def _mutations():
    """A strategy of edits of a file's lines: delete, duplicate, swap, change a number,
    insert random bytes (as text, or raw)."""
    line = st.integers(0, 10_000)
    number = st.one_of(
        st.integers(-1000, 100_000).map(str),
        st.floats(allow_nan=True, allow_infinity=True).map(repr),
        st.sampled_from(["nan", "-inf", "1e309", "0x10", "1,5", "", "-0"]),
    )
    return st.lists(
        st.one_of(
            st.tuples(st.just("delete"), line),
            st.tuples(st.just("duplicate"), line),
            st.tuples(st.just("swap"), line, line),
            st.tuples(st.just("number"), line, st.integers(0, 10), number),
            st.tuples(st.just("bytes"), line, st.binary(min_size=1, max_size=8)),
        ),
        min_size=1,
        max_size=4,
    )


def _mutate(text: str, edits) -> bytes:
    lines = text.splitlines()
    raw = None
    for edit in edits:
        if not lines:
            break
        kind, i = edit[0], edit[1] % len(lines)
        if kind == "delete":
            del lines[i]
        elif kind == "duplicate":
            lines.insert(i, lines[i])
        elif kind == "swap":
            j = edit[2] % len(lines)
            lines[i], lines[j] = lines[j], lines[i]
        elif kind == "number":
            tokens = lines[i].split()
            if tokens:
                tokens[edit[2] % len(tokens)] = edit[3]
                lines[i] = "   ".join(tokens)
        else:  # raw bytes spliced into the encoded file at that line
            before = "\n".join(lines[:i]).encode()
            raw = before + edit[2] + "\n".join(lines[i:]).encode()
    return raw if raw is not None else "\n".join(lines).encode()


@pytest.mark.parametrize("fmt", ["solomon", "vrplib"])
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(edits=_mutations())
def test_a_mutated_instance_file_reads_as_a_valid_instance_or_raises_value_error(
    tmp_path_factory, fmt, edits
):
    from test_instance_files import SOLOMON, VRPLIB

    from jaxvrp import read_instance, validate_instance

    path = tmp_path_factory.mktemp("mutated") / f"{fmt}.txt"
    path.write_bytes(_mutate(SOLOMON if fmt == "solomon" else VRPLIB, edits))
    try:
        config, instance = read_instance(path, num_vehicles=2)
    except ValueError as e:
        assert str(path) in str(e)  # every message names the file
        return
    validate_instance(config, instance)  # whatever reads is an instance the env can play
    assert config.num_customers >= 1 and config.horizon > 0
