"""Per-instance sizes inside static buffers (SPEC section 1, "Per-instance sizes").

A padded instance must play exactly like the same instance unpadded: every step's
observation, reward and state of the padded JAX environment are compared with the plain
NumPy reference run on the unpadded instance, with the padding rows full of data that
would change everything if it were read. Mixed-size batches: sizes drawn from their
ranges, k clamped to the instance, padding never observed nor chosen.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvrp import ABSENT, VRPTW, EnvConfig, batch_reset, pad_instance, random_policy, rollout
from jaxvrp.env.reference import ReferenceEnv
from jaxvrp.env.rollout import episode_outcomes
from jaxvrp.eval import View, sweep_instances

# One xdist worker runs this module (pyproject: --dist loadgroup): its module fixtures and
# cached programs are built once, not once per worker.
pytestmark = pytest.mark.xdist_group("padding")

SMALL = EnvConfig(num_customers=9, num_vehicles=3, dynamic_ratio=0.5, speed_factors=(0.6, 1.0, 1.5))
BIG = EnvConfig(num_customers=14, num_vehicles=5, dynamic_ratio=0.5)  # the buffers
TOL = dict(rtol=1e-5, atol=1e-4)


@functools.cache
def padded_env(selection: str):
    env = VRPTW(BIG, selection=selection)
    m, n = BIG.num_vehicles, BIG.num_customers
    return (
        jax.jit(env.init),
        jax.jit(env.step),
        jax.jit(lambda s: env.observe(s, m - 1, n)),
    )


def junk_padding(instance, seed: int):
    """`instance` padded to BIG's buffers, the padding rows drawn at random: customers
    on the grid (some at the depot), with windows, known at t = 0, fast vehicles."""
    rng = np.random.default_rng(seed)
    p = jax.device_get(pad_instance(instance, BIG.num_customers, BIG.num_vehicles))
    n, m = SMALL.num_customers, SMALL.num_vehicles
    extra = BIG.num_customers - n
    xy = p.customer_xy.copy()
    xy[n:] = rng.integers(0, 101, (extra, 2))
    xy[n] = p.depot_xy  # a padding customer right at the depot: nearest of all
    speed = p.speed.copy()
    speed[m:] = 5.0
    speed[:, n + 1 :] = 5.0
    return p.replace(
        customer_xy=xy,
        ready=np.where(np.arange(BIG.num_customers) < n, p.ready, 0.0).astype(np.float32),
        due=np.where(np.arange(BIG.num_customers) < n, p.due, 480.0).astype(np.float32),
        service=np.where(np.arange(BIG.num_customers) < n, p.service, 1.0).astype(np.float32),
        price=np.where(np.arange(BIG.num_customers) < n, p.price, 9.0).astype(np.float32),
        speed=speed,
    )


def assert_view_matches(obs, ref_obs, where: str) -> None:
    """The padded observation holds the reference's slots first; its extra slots are empty."""
    k2, k1 = ref_obs["customer_nodes"].shape[0], ref_obs["vehicle_ids"].shape[0]
    for field, k in (("customer_nodes", k2), ("customer_mask", k2), ("vehicle_ids", k1),
                     ("vehicle_mask", k1)):  # fmt: skip
        got = np.asarray(getattr(obs, field))
        np.testing.assert_array_equal(got[:k], ref_obs[field], err_msg=f"{field} {where}")
        assert not np.any(got[k:]), f"{field}: padding slots filled {where}"
    np.testing.assert_array_equal(obs.action_mask[: 1 + k2], ref_obs["action_mask"], where)
    assert not np.any(obs.action_mask[1 + k2 :]), where
    for field, k in (("customer_features", k2), ("vehicle_features", k1)):
        got = np.asarray(getattr(obs, field))
        np.testing.assert_allclose(got[:k], ref_obs[field], **TOL, err_msg=f"{field} {where}")
        assert not np.any(got[k:]), f"{field}: padding slots filled {where}"
    for field in ("self_features", "depot_features"):
        np.testing.assert_allclose(getattr(obs, field), ref_obs[field], **TOL, err_msg=where)
    assert int(obs.vehicle) == ref_obs["vehicle"], where


def assert_state_matches(state, ref: ReferenceEnv, where: str) -> None:
    n, m = SMALL.num_customers, SMALL.num_vehicles
    np.testing.assert_allclose(state.time, ref.time, rtol=1e-5, err_msg=f"time {where}")
    assert int(state.vehicle) == ref.vehicle, where
    np.testing.assert_array_equal(state.status[:n], ref.status, err_msg=f"status {where}")
    assert np.all(state.status[n:] == ABSENT), f"padding customer status {where}"
    np.testing.assert_array_equal(state.vehicle_node[:m], ref.vehicle_node, err_msg=where)
    np.testing.assert_allclose(state.vehicle_avail[:m], ref.vehicle_avail, rtol=1e-5)
    np.testing.assert_array_equal(state.vehicle_done[:m], ref.vehicle_done, err_msg=where)
    assert np.all(state.vehicle_done[m:]), f"padding vehicle acts {where}"
    assert not np.any(state.vehicle_node[m:]) and not np.any(state.vehicle_avail[m:]), where
    np.testing.assert_allclose(state.total_reward, ref.total_reward, rtol=1e-5, err_msg=where)
    assert int(state.step_count) == ref.step_count and bool(state.done) == ref.done, where


CASES = [(sel, seed) for sel in ("ranks", "top_k") for seed in range(4)]


@pytest.mark.parametrize(("selection", "seed"), CASES, ids=[f"{s}-{i}" for s, i in CASES])
def test_padded_instance_plays_like_the_unpadded_one_in_the_reference(selection, seed):
    """Every step: observation (the PO view and the FO view), reward, invalid flag and
    state of the padded instance equal the NumPy reference's on the unpadded instance.
    The padded episode is asked for k up to the buffers (clamped to the instance's own
    m - 1 and n); actions include padding nodes, which are invalid."""
    init, step, observe_full = padded_env(selection)
    n, m = SMALL.num_customers, SMALL.num_vehicles
    rng = np.random.default_rng(seed)
    small = VRPTW(SMALL).generate(jax.random.key(seed))
    padded = junk_padding(small, seed)
    k1, k2 = (m - 1, n) if seed == 0 else (int(rng.integers(0, m)), int(rng.integers(1, n + 1)))
    asked = (BIG.num_vehicles - 1, BIG.num_customers) if seed == 0 else (k1, k2)
    ref = ReferenceEnv(SMALL, jax.device_get(small), k1, k2)
    ref_obs = ref.reset()
    state, ts = jax.device_get(init(padded, np.int32(asked[0]), np.int32(asked[1])))
    assert (int(state.k1), int(state.k2)) == (k1, k2), "k not clamped to the instance"
    assert_state_matches(state, ref, "at init")
    assert_view_matches(ts.observation, ref_obs, "at init")
    np.testing.assert_allclose(ts.reward, ref.last_reward, rtol=1e-5)
    padding_tried = 0
    for decision in range(BIG.max_steps):
        if ref.done:
            break
        obs = ts.observation
        nodes = np.concatenate([[0], obs.customer_nodes])
        if rng.random() < 0.15:
            node = int(rng.integers(n + 1, BIG.num_customers + 1))  # a padding customer
            padding_tried += 1
        else:
            node = int(nodes[rng.choice(np.flatnonzero(obs.action_mask))])
        where = f"[{selection} seed {seed} decision {decision} node {node}]"
        ref_obs, ref_reward, ref_done, ref_invalid = ref.step(node)
        state, ts = jax.device_get(step(state, np.int32(node)))
        assert bool(ts.extras["invalid_action"]) == ref_invalid, f"invalid {where}"
        if node > n:
            assert ref_invalid, where
        np.testing.assert_allclose(ts.reward, ref_reward, rtol=1e-5, err_msg=where)
        assert bool(ts.done) == ref_done, where
        assert_state_matches(state, ref, where)
        assert_view_matches(ts.observation, ref_obs, where)
        if decision % 3 == 0:
            fo = jax.device_get(observe_full(state))
            assert_view_matches(fo, ref.observe(m - 1, n, K1=m - 1, K2=n), f"FO {where}")
    assert ref.done and bool(state.done)
    assert padding_tried > 0 or seed == 0


MIXED = EnvConfig(
    num_customers=12,
    num_vehicles=4,
    dynamic_ratio=0.3,
    num_customers_range=(3, 12),
    num_vehicles_range=(1, 4),
)


@functools.cache
def mixed_rollout():
    env = VRPTW(MIXED)

    def run(key, states, timesteps):
        final, _, traj = rollout(
            env, random_policy, key, states, timesteps, record_observations=True
        )
        return final, traj

    return env, jax.jit(run)


def test_mixed_size_batch_draws_sizes_and_never_shows_padding():
    """A batch of a mixed-size config: n and m drawn over their whole ranges; k clamped to
    each instance; no padding customer or vehicle ever observed, acting or rewarded; every
    reward within [-n, n]; every episode ends within the buffers' max_steps."""
    env, run = mixed_rollout()
    states, timesteps = batch_reset(env, jax.random.key(3), 256, 3, 12)
    n = np.asarray(states.instance.num_customers)
    m = np.asarray(states.instance.num_vehicles)
    assert n.min() == 3 and n.max() == 12 and m.min() == 1 and m.max() == 4
    np.testing.assert_array_equal(states.k1, np.minimum(3, m - 1))
    np.testing.assert_array_equal(states.k2, np.minimum(12, n))
    final, traj = jax.device_get(run(jax.random.key(4), states, timesteps))
    obs = traj.observation
    live = traj.valid
    seen = ~live[..., None] | (obs.customer_nodes <= n[:, None, None])
    assert np.all(seen), "padding customer observed"
    assert np.all(~live[..., None] | ~obs.vehicle_mask | (obs.vehicle_ids < m[:, None, None]))
    assert np.all(~live | (traj.vehicle < m[:, None])), "a padding vehicle acted"
    out = jax.device_get(episode_outcomes(final, traj))
    assert np.all(out["reward"] <= n) and np.all(out["reward"] >= -n)
    assert np.all(out["served"] + out["late"] + out["expired"] == n), "padding counted"
    assert np.all(final.done) and out["invalid"].sum() == 0
    assert np.all((final.status == ABSENT) == (np.arange(12)[None] >= n[:, None]))


def test_a_fleet_ratio_draws_each_fleet_from_its_own_size():
    """m = round(r n), r ~ U(lo, hi), clipped to [1, M]: every draw within the rounded
    bounds, the bounds themselves reached over a batch, and a fixed-size config unchanged
    by the option's key."""
    config = EnvConfig(num_customers=40, num_vehicles=8, num_customers_range=(4, 40),
                       fleet_ratio_range=(0.05, 0.25))  # fmt: skip
    inst = jax.jit(jax.vmap(VRPTW(config).generate))(jax.random.split(jax.random.key(5), 512))
    n, m = np.asarray(inst.num_customers), np.asarray(inst.num_vehicles)
    assert np.all(m >= np.maximum(1, np.round(0.05 * n) - 1)) and np.all(m <= 8)
    assert np.all(m <= np.clip(np.round(0.25 * n) + 1, 1, 8))
    assert m.min() == 1 and m.max() == 8 and config.mixed_sizes
    ratio = m[n >= 36] / n[n >= 36]
    assert ratio.min() < 0.08 and ratio.max() > 0.19  # the range is covered at large n
    fixed = VRPTW(EnvConfig(num_customers=40, num_vehicles=8)).generate(jax.random.key(5))
    assert fixed.num_vehicles is None
    for bad in ((0.0, 0.2), (0.3, 0.2), (0.1,)):
        with pytest.raises(ValueError, match="fleet_ratio_range"):
            EnvConfig(fleet_ratio_range=bad)
    with pytest.raises(ValueError, match="fleet_ratio_range must be None when num_vehicles"):
        EnvConfig(num_vehicles=4, num_vehicles_range=(1, 4), fleet_ratio_range=(0.1, 0.2))
    single = config.at_size(20, 4)
    assert (single.num_customers, single.num_vehicles, single.mixed_sizes) == (20, 4, False)


def test_sizes_and_ranges_are_checked():
    with pytest.raises(ValueError, match="num_customers_range"):
        EnvConfig(num_customers=10, num_customers_range=(5, 11))
    with pytest.raises(ValueError, match="num_vehicles_range"):
        EnvConfig(num_vehicles=4, num_vehicles_range=(0, 4))
    env = VRPTW(BIG)
    inst = pad_instance(VRPTW(SMALL).generate(jax.random.key(0)), 14, 5)
    for field, bad in (("num_customers", 15), ("num_customers", 0), ("num_vehicles", 6)):
        with pytest.raises(ValueError, match=field):
            env.init(inst.replace(**{field: jnp.asarray(bad, jnp.int32)}), 1, 1)
    with pytest.raises(ValueError, match="num_customers must be an int >= 9"):
        pad_instance(VRPTW(SMALL).generate(jax.random.key(0)), 8, 5)
    with pytest.raises(ValueError, match="already padded"):
        pad_instance(inst.replace(num_customers=jnp.asarray(3)), 20, 5)
    # Under vmap the sizes a batch already holds are traced: they are kept, not replaced.
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), inst)
    batch = batch.replace(num_customers=jnp.array([3, 14]), num_vehicles=jnp.array([2, 5]))
    again = jax.vmap(lambda x: pad_instance(x, 16, 6))(batch)
    assert again.num_customers.tolist() == [3, 14] and again.num_vehicles.tolist() == [2, 5]


def test_a_sweep_padded_into_one_pair_of_buffers_compiles_once_and_scores_the_same():
    """Two sets of different sizes padded into the same buffers: the second reuses the
    first's compiled programs, and the padded sweep's per-instance rewards equal those of
    the unpadded sweep."""
    buffers = EnvConfig(num_customers=8, num_vehicles=3)
    timings = []
    for i, (n, m) in enumerate(((5, 2), (7, 3))):
        cfg = EnvConfig(num_customers=n, num_vehicles=m)
        instances = jax.vmap(VRPTW(cfg).generate)(jax.random.split(jax.random.key(i), 6))
        views = [View("k2", m - 1, 3)]
        pad = jax.vmap(lambda x: pad_instance(x, 8, 3))(instances)
        padded = sweep_instances(
            f"set{i}", buffers, pad, [], views=views, progress=False, set_sizes=(n, m)
        )
        assert {(r["N"], r["M"]) for r in padded.rows} == {(n, m)}
        timings.append(padded.timings)
        if i == 0:
            plain = sweep_instances(f"set{i}", cfg, instances, [], views=views, progress=False)
            assert plain.rewards.keys() == padded.rewards.keys()
            for key, rewards in plain.rewards.items():
                np.testing.assert_array_equal(padded.rewards[key], rewards, err_msg=str(key))
    assert [t["program"] for t in timings[0]] == [t["program"] for t in timings[1]]
    assert all(t["compile_s"] < 0.5 for t in timings[1]), "the second set recompiled"
