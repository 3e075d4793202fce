"""Tests of the plain-NumPy reference environment alone, on hand-built instances.

Every expected value is worked out by hand in the comments (all speeds are 1 km/min
unless a test says otherwise, so travel time = distance).
"""

from __future__ import annotations

import itertools
import math
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.reference import EXPIRED, HIDDEN, LATE, PENDING, SERVED, ReferenceEnv


def make_instance(
    customers,
    *,
    num_vehicles=1,
    depot=(0.0, 0.0),
    ready=None,
    due=None,
    service=None,
    has_tw=None,
    price=None,
    reveal=None,
    speed=None,
    horizon=100.0,
):
    """A SimpleNamespace instance; defaults: no window (ready 0, due H), service 0,
    price 1, reveal 0, every speed 1."""
    n = len(customers)

    def arr(value, default, dtype=np.float64):
        return np.full(n, default, dtype) if value is None else np.asarray(value, dtype)

    return SimpleNamespace(
        depot_xy=np.asarray(depot, np.float64),
        customer_xy=np.asarray(customers, np.float64).reshape(n, 2),
        ready=arr(ready, 0.0),
        due=arr(due, horizon),
        service=arr(service, 0.0),
        has_tw=arr(has_tw, False, bool),
        price=arr(price, 1.0),
        reveal=arr(reveal, 0.0),
        speed=(np.ones((num_vehicles, n + 1)) if speed is None else np.asarray(speed, np.float64)),
    )


def make_env(customers, *, num_vehicles=1, k1=None, k2=None, penalty=1.0, horizon=100.0, **kw):
    config = EnvConfig(
        num_customers=len(customers),
        num_vehicles=num_vehicles,
        horizon=horizon,
        penalty=penalty,
    )
    instance = make_instance(customers, num_vehicles=num_vehicles, horizon=horizon, **kw)
    k1 = config.K1 if k1 is None else k1
    k2 = config.K2 if k2 is None else k2
    return ReferenceEnv(config, instance, k1, k2)


def check_total(env):
    """Total reward = sum(price of SERVED) - (#LATE + #EXPIRED) * penalty."""
    served = env.status == SERVED
    bad = np.isin(env.status, (LATE, EXPIRED)).sum()
    assert env.total_reward == pytest.approx(env.price[served].sum() - bad * env.penalty)


# ---------------------------------------------------------------------------- serving


def test_serve_waits_for_ready_time():
    # Customer at (3, 4): dist 5. Window [10, 50], service 5, price 2.
    env = make_env([(3, 4)], ready=[10], due=[50], service=[5], has_tw=[True], price=[2])
    obs = env.reset()
    assert env.time == 0.0 and env.vehicle == 0 and env.last_reward == 0.0
    assert env.status.tolist() == [PENDING]
    np.testing.assert_allclose(obs["self_features"], [0, 0, 0])
    np.testing.assert_allclose(obs["depot_features"], [0, 0, 0])
    # (dx, dy, dist, ready - t, due - t, service, has_tw, price)
    np.testing.assert_allclose(obs["customer_features"], [[3, 4, 5, 10, 50, 5, 1, 2]])
    assert obs["customer_nodes"].tolist() == [1]
    assert obs["action_mask"].tolist() == [True, True]
    assert obs["vehicle_features"].shape == (0, 5)  # M = 1: no other vehicle

    # Arrival 5 <= due 50, start max(5, 10) = 10, available at 10 + 5 = 15; +2.
    obs, reward, done, invalid = env.step(1)
    assert (reward, done, invalid) == (2.0, True, False)  # nothing left open: end
    assert env.status.tolist() == [SERVED]
    assert env.vehicle_node.tolist() == [1]
    assert env.vehicle_avail.tolist() == [15.0]
    assert env.time == 15.0  # the advance still moves the clock to the vehicle
    assert not env.vehicle_done[0]  # 15 < H and it never chose a final depot action
    assert env.step_count == 1 and env.total_reward == 2.0
    np.testing.assert_allclose(obs["self_features"], [3, 4, 15])
    np.testing.assert_allclose(obs["depot_features"], [-3, -4, 5])
    assert not obs["customer_mask"].any()
    check_total(env)


def test_serve_without_wait_and_speed_per_destination():
    # Customer at (6, 8): dist 10, speed towards node 1 is 2 -> travel 5; ready 0.
    # Then back to the depot at speed[0, 0] = 0.5 -> travel 20.
    env = make_env([(6, 8), (0, 1)], service=[3, 0], reveal=[0, 50], speed=[[0.5, 2.0, 1.0]])
    env.reset()
    _, reward, done, _ = env.step(1)  # arrival 5, start 5, avail 8
    assert (reward, done) == (1.0, False)
    assert env.vehicle_avail[0] == 8.0 and env.time == 8.0
    _, reward, done, _ = env.step(0)  # back: avail 8 + 10 / 0.5 = 28
    assert (reward, done) == (0.0, False)
    assert env.vehicle_node[0] == 0 and env.vehicle_avail[0] == 28.0 and env.time == 28.0


def test_late_visit_penalised_and_vehicle_stays_at_customer():
    # Customer at (30, 40): dist 50 > due 20 -> LATE, -penalty (2), available at 50.
    env = make_env([(30, 40)], due=[20], has_tw=[True], penalty=2.0)
    env.reset()
    _, reward, done, invalid = env.step(1)
    assert (reward, done, invalid) == (-2.0, True, False)
    assert env.status.tolist() == [LATE]
    assert env.vehicle_node[0] == 1 and env.vehicle_avail[0] == 50.0
    assert env.total_reward == -2.0
    check_total(env)


def test_arrival_exactly_at_due_is_served():
    # dist 5 = due 5: arrival <= due, served.
    env = make_env([(3, 4)], due=[5], has_tw=[True])
    env.reset()
    _, reward, _, _ = env.step(1)
    assert reward == 1.0 and env.status[0] == SERVED


# ---------------------------------------------------------------------------- expiry


def test_pending_customer_expires_while_clock_moves():
    # Node 1 at (10, 0), price 3, service 10: arrival 10, available at 20.
    # Node 2 at (0, 5), due 15: at t = 20, 15 < 20 -> EXPIRED, -1 in the same step.
    env = make_env([(10, 0), (0, 5)], due=[100, 15], service=[10, 0], price=[3, 1])
    obs = env.reset()
    assert obs["customer_nodes"].tolist() == [2, 1]  # dist 5 before dist 10
    _, reward, done, _ = env.step(1)
    assert reward == 3.0 - 1.0 and done  # nothing open after the expiry: end
    assert env.status.tolist() == [SERVED, EXPIRED]
    check_total(env)


def test_expiry_is_strict_then_late():
    # Node 2's due is 20 = the clock after serving node 1: not expired (due < t is strict).
    # From (10, 0) to (0, 5): dist sqrt(125) ~ 11.18, arrival 31.18 > 20 -> LATE.
    env = make_env([(10, 0), (0, 5)], due=[100, 20], service=[10, 0])
    env.reset()
    _, reward, done, _ = env.step(1)
    assert (reward, done) == (1.0, False)
    assert env.time == 20.0 and env.status.tolist() == [SERVED, PENDING]
    _, reward, done, _ = env.step(2)
    assert (reward, done) == (-1.0, True)
    assert env.status.tolist() == [SERVED, LATE]
    assert env.vehicle_avail[0] == pytest.approx(20 + math.sqrt(125))
    check_total(env)


def test_expired_at_reset():
    # A customer due before the first decision cannot happen at t = 0 (due >= 0), but a
    # negative due is legal data: it expires in the reset's advance, reward -1.
    env = make_env([(1, 0), (2, 0)], due=[-1, 100])
    env.reset()
    assert env.last_reward == -1.0 and env.total_reward == -1.0
    assert env.status.tolist() == [EXPIRED, PENDING] and not env.done


# ---------------------------------------------------------------------------- reveal


def test_reveal_and_depot_wait_until_next_reveal():
    # Node 1 at (3, 4) known at 0; node 2 at (6, 8) revealed at 30; node 3 at 60.
    env = make_env([(3, 4), (6, 8), (0, 1)], reveal=[0, 30, 60])
    obs = env.reset()
    assert env.status.tolist() == [PENDING, HIDDEN, HIDDEN]
    assert obs["customer_nodes"].tolist() == [1, 0, 0]
    assert obs["customer_mask"].tolist() == [True, False, False]
    # Depot while at the depot with hidden customers: wait until min hidden reveal = 30.
    obs, reward, done, invalid = env.step(0)
    assert (reward, done, invalid) == (0.0, False, False)
    assert env.vehicle_avail[0] == 30.0 and env.time == 30.0 and not env.vehicle_done[0]
    assert env.status.tolist() == [PENDING, PENDING, HIDDEN]
    # Relative times at t = 30: ready - t = -30, due - t = 70.
    np.testing.assert_allclose(obs["customer_features"][0], [3, 4, 5, -30, 70, 0, 0, 1])
    assert obs["customer_nodes"].tolist() == [1, 2, 0]
    # Wait again: the next reveal after 30 is 60.
    env.step(0)
    assert env.time == 60.0 and env.status.tolist() == [PENDING, PENDING, PENDING]
    assert env.step_count == 2


def test_reveal_exactly_now_is_pending():
    # reveal == t counts as revealed (reveal <= t).
    env = make_env([(3, 4), (6, 8)], reveal=[0, 5])
    env.reset()
    env.step(1)  # arrival 5, service 0: avail 5 = reveal of node 2
    assert env.time == 5.0 and env.status.tolist() == [SERVED, PENDING]


def test_depot_from_depot_without_hidden_finishes_vehicle():
    # Two vehicles, one pending customer, nothing hidden. Vehicle 0 chooses the depot at
    # the depot: it is done. Vehicle 1 acts next (same avail 0) and serves the customer.
    env = make_env([(3, 4)], num_vehicles=2)
    env.reset()
    _, reward, done, invalid = env.step(0)
    assert (reward, done, invalid) == (0.0, False, False)
    assert env.vehicle_done.tolist() == [True, False]
    assert env.vehicle_avail[0] == 0.0  # unchanged
    assert env.vehicle == 1 and env.time == 0.0
    _, reward, done, _ = env.step(1)
    assert (reward, done) == (1.0, True)
    check_total(env)


# ---------------------------------------------------------------------------- the end


def test_all_vehicles_done_ends_and_expires_open_customers():
    # One vehicle, node 1 at (30, 40) dist 50, service 60: served, avail 110 >= H = 100,
    # so the vehicle is done in that very step. Node 2 (pending, far) and node 3 (hidden
    # until 80) become EXPIRED at the end: step reward 1 - 2 = -1.
    env = make_env([(30, 40), (90, 90), (1, 1)], service=[60, 0, 0], reveal=[0, 0, 80], penalty=1.0)
    env.reset()
    assert env.status.tolist() == [PENDING, PENDING, HIDDEN]
    _, reward, done, _ = env.step(1)
    assert (reward, done) == (-1.0, True)
    assert env.vehicle_done.tolist() == [True]
    assert env.status.tolist() == [SERVED, EXPIRED, EXPIRED]
    # Every vehicle done: the clock and the acting vehicle keep their values.
    assert env.time == 0.0 and env.vehicle == 0
    assert env.total_reward == -1.0
    check_total(env)


def test_finish_at_depot_ends_episode_with_end_penalties():
    # One vehicle at the depot, two pending customers, none hidden: depot -> done, the
    # episode ends, both pending customers expire (penalty 0.5 each): reward -1.
    env = make_env([(1, 0), (0, 1)], penalty=0.5)
    env.reset()
    obs, reward, done, invalid = env.step(0)
    assert (reward, done, invalid) == (-1.0, True, False)
    assert env.status.tolist() == [EXPIRED, EXPIRED]
    assert not obs["customer_mask"].any()
    check_total(env)


def test_depot_wait_until_reveal_after_horizon_is_done():
    # The only hidden customer is revealed at 150 > H: waiting sets avail 150 >= H, done.
    env = make_env([(3, 4)], reveal=[150])
    env.reset()
    assert env.status.tolist() == [HIDDEN] and not env.done
    _, reward, done, _ = env.step(0)
    assert (reward, done) == (-1.0, True)
    assert env.vehicle_avail[0] == 150.0 and env.vehicle_done[0]
    assert env.status.tolist() == [EXPIRED]


def test_steps_after_end_are_noops():
    env = make_env([(3, 4)])
    env.reset()
    env.step(1)
    assert env.done
    before = (env.time, env.vehicle, env.status.copy(), env.vehicle_avail.copy())
    for node in (0, 1, 99, -5):
        obs, reward, done, invalid = env.step(node)
        assert (reward, done, invalid) == (0.0, True, False)
    assert env.step_count == 1 and env.total_reward == 1.0
    assert (env.time, env.vehicle) == before[:2]
    np.testing.assert_array_equal(env.status, before[2])
    np.testing.assert_array_equal(env.vehicle_avail, before[3])
    assert obs["vehicle"] == 0


def test_step_before_reset_raises_and_reset_restarts():
    env = make_env([(3, 4)])
    with pytest.raises(RuntimeError):
        env.step(0)
    env.reset()
    env.step(1)
    env.reset()
    assert env.time == 0.0 and env.status.tolist() == [PENDING]
    assert env.total_reward == 0.0 and env.step_count == 0 and not env.done


# ---------------------------------------------------------------------------- ties


def test_customer_ties_go_to_lower_index_and_k2_truncates():
    # From the depot (0, 0): node 1 (5, 0) d2 25, node 2 (0, 5) d2 25, node 3 (3, 4) d2 25,
    # node 4 (1, 1) d2 2. Sorted: 4, then the tie 1, 2, 3 in index order.
    customers = [(5, 0), (0, 5), (3, 4), (1, 1)]
    env = make_env(customers, k2=4)
    obs = env.reset()
    assert obs["customer_nodes"].tolist() == [4, 1, 2, 3]
    obs = env.observe(0, 2)
    assert obs["customer_nodes"].tolist() == [4, 1, 0, 0]
    assert obs["customer_mask"].tolist() == [True, True, False, False]
    assert obs["action_mask"].tolist() == [True, True, True, False, False]
    np.testing.assert_array_equal(obs["customer_features"][2:], 0.0)


def test_vehicle_selection_and_vehicle_ties():
    # Four vehicles, all free at 0: they act in index order 0, 1, 2, 3 (ties: lowest).
    # v0 -> node 1 (5, 0), v1 -> node 2 (1, 0), v2 -> node 3 (0, 5); service 10 each.
    # Availability: v0 5 + 10 = 15, v1 1 + 10 = 11, v2 5 + 10 = 15.
    # v3 at the depot: v1 at d2 1, then the tie v0 / v2 at d2 25 in index order.
    customers = [(5, 0), (1, 0), (0, 5), (50, 50)]
    env = make_env(customers, num_vehicles=4, service=[10, 10, 10, 0])
    obs = env.reset()
    assert obs["vehicle"] == 0 and obs["vehicle_ids"].tolist() == [1, 2, 3]  # all at 0
    for v, node in enumerate([1, 2, 3]):
        assert env.vehicle == v
        obs, _, _, _ = env.step(node)
    assert env.vehicle == 3 and env.time == 0.0
    assert obs["vehicle_ids"].tolist() == [1, 0, 2]
    assert obs["vehicle_mask"].all()
    # (dx, dy, dist, avail - t, done)
    np.testing.assert_allclose(
        obs["vehicle_features"], [[1, 0, 1, 11, 0], [5, 0, 5, 15, 0], [0, 5, 5, 15, 0]]
    )
    # k1 = 2 keeps the two nearest; the third slot is unfilled (zeros, id 0).
    obs = env.observe(2, 1)
    assert obs["vehicle_ids"].tolist() == [1, 0, 0]
    assert obs["vehicle_mask"].tolist() == [True, True, False]
    np.testing.assert_array_equal(obs["vehicle_features"][2], 0.0)
    # v3 finishes at the depot (node 4 still pending, nothing hidden): done. Next is v1
    # (avail 11 < 15), at t = 11; v3 is observed with its done flag.
    obs, _, _, _ = env.step(0)
    assert env.vehicle_done.tolist() == [False, False, False, True]
    assert env.vehicle == 1 and env.time == 11.0
    # From v1 at (1, 0): v0 (5, 0) d2 16, v3 (0, 0) d2 1, v2 (0, 5) d2 26.
    assert obs["vehicle_ids"].tolist() == [3, 0, 2]
    np.testing.assert_allclose(obs["vehicle_features"][0], [-1, 0, 1, 0 - 11, 1])


def test_vehicle_avail_ties_go_to_lower_index():
    # v0 and v1 both reach availability 10 (customers at (10, 0) and (0, 10), service 0):
    # after v1's action the clock moves to 10 and v0 acts first, then v1.
    env = make_env([(10, 0), (0, 10), (20, 0), (0, 20)], num_vehicles=2)
    env.reset()
    env.step(1)  # v0
    env.step(2)  # v1
    assert env.vehicle == 0 and env.time == 10.0
    env.step(3)  # v0: (10, 0) -> (20, 0): avail 20
    assert env.vehicle == 1 and env.time == 10.0


# ---------------------------------------------------------------------------- invalid


def test_invalid_actions_execute_as_depot_without_penalty():
    # Nodes 1 (1, 0), 2 (2, 0), 3 (3, 0), node 4 (9, 9) hidden until 50; one vehicle, and
    # k2 = 1: from the depot only node 1 is observed.
    env = make_env([(1, 0), (2, 0), (3, 0), (9, 9)], k2=1, reveal=[0, 0, 0, 50])
    obs = env.reset()
    assert obs["customer_nodes"].tolist() == [1, 0, 0, 0]  # K2 = N = 4 slots
    # Node 3 is PENDING but outside the view: invalid -> depot while at the depot ->
    # wait until the next reveal, 50. No penalty.
    _, reward, done, invalid = env.step(3)
    assert (reward, done, invalid) == (0.0, False, True)
    assert env.time == 50.0 and env.status.tolist() == [PENDING] * 4
    # Node 1: valid, arrival 50 + 1 = 51, served, service 0.
    obs, reward, _, invalid = env.step(1)
    assert (reward, invalid) == (1.0, False) and env.time == 51.0
    assert obs["customer_nodes"].tolist() == [2, 0, 0, 0]  # from (1, 0)
    # Node 1 again (SERVED, not observed): invalid -> back to the depot, 51 + 1 = 52.
    _, reward, done, invalid = env.step(1)
    assert (reward, done, invalid) == (0.0, False, True)
    assert env.vehicle_node[0] == 0 and env.vehicle_avail[0] == 52.0
    assert env.step_count == 3
    # Node 5 > N: invalid -> depot at the depot with nothing hidden -> the vehicle is
    # done, so the episode ends and nodes 2, 3, 4 expire: -3, and still no extra penalty.
    _, reward, done, invalid = env.step(5)
    assert (reward, done, invalid) == (-3.0, True, True)
    assert env.status.tolist() == [SERVED, EXPIRED, EXPIRED, EXPIRED]
    assert env.total_reward == 1.0 - 3.0
    check_total(env)


@pytest.mark.parametrize("bad", [-1, 3, 100, 2.0, None, "1"])
def test_invalid_node_from_customer_returns_to_depot(bad):
    # Vehicle at node 1 (3, 4) after serving it (t = 5); node 2 (6, 8) pending.
    env = make_env([(3, 4), (6, 8)])
    env.reset()
    env.step(1)
    assert env.time == 5.0
    _, reward, done, invalid = env.step(bad)
    # Back to the depot: 5 + 5 = 10, no penalty, state intact.
    assert (reward, done, invalid) == (0.0, False, True)
    assert env.vehicle_node[0] == 0 and env.vehicle_avail[0] == 10.0
    assert env.status.tolist() == [SERVED, PENDING]


def test_numpy_integer_actions_are_accepted():
    env = make_env([(3, 4)])
    env.reset()
    _, reward, _, invalid = env.step(np.int32(1))
    assert reward == 1.0 and not invalid


# ---------------------------------------------------------------------------- checks


def test_k_out_of_range_raises():
    config = EnvConfig(num_customers=3, num_vehicles=2, horizon=100.0)
    instance = make_instance([(1, 0), (2, 0), (3, 0)], num_vehicles=2)
    for k1, k2 in [(-1, 1), (2, 1), (0, 0), (0, 4), (0.5, 1)]:
        with pytest.raises(ValueError):
            ReferenceEnv(config, instance, k1, k2)
    ReferenceEnv(config, instance, 1, 3)
    config = EnvConfig(num_customers=3, num_vehicles=3, max_k1=1, max_k2=2)
    instance = make_instance([(1, 0), (2, 0), (3, 0)], num_vehicles=3)
    with pytest.raises(ValueError):
        ReferenceEnv(config, instance, 2, 1)  # k1 > K1 = 1
    with pytest.raises(ValueError):
        ReferenceEnv(config, instance, 1, 3)  # k2 > K2 = 2
    env = ReferenceEnv(config, instance, 1, 2)
    env.reset()
    with pytest.raises(ValueError):
        env.observe(2, 2)  # k1 > K1 by default
    with pytest.raises(ValueError):
        env.observe(0, 3, K2=4)  # K2 > N


def test_observation_shapes_follow_buffers():
    config = EnvConfig(num_customers=3, num_vehicles=3, horizon=100.0, max_k1=1, max_k2=2)
    instance = make_instance([(1, 0), (2, 0), (3, 0)], num_vehicles=3)
    env = ReferenceEnv(config, instance, 1, 2)
    obs = env.reset()
    assert obs["customer_features"].shape == (2, 8)
    assert obs["customer_nodes"].shape == (2,)
    assert obs["action_mask"].shape == (3,)
    assert obs["vehicle_features"].shape == (1, 5)
    assert obs["vehicle_ids"].shape == (1,) and obs["vehicle_mask"].shape == (1,)
    fo = env.observe(2, 3, K1=2, K2=3)  # the FO view of the same state
    assert fo["customer_nodes"].tolist() == [1, 2, 3]
    assert fo["vehicle_ids"].tolist() == [1, 2]
    assert fo["customer_features"].dtype == np.float64


def test_reference_does_not_import_jax():
    # Loaded from its file alone (the package's __init__ may import jax itself).
    import jaxvrp.env.reference

    code = (
        "import importlib.util, sys\n"
        f"spec = importlib.util.spec_from_file_location('ref', {jaxvrp.env.reference.__file__!r})\n"
        "mod = importlib.util.module_from_spec(spec)\n"
        "spec.loader.exec_module(mod)\n"
        "assert 'jax' not in sys.modules, 'jax imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# ---------------------------------------------------------------------------- properties


@st.composite
def episodes(draw):
    """A random small instance (integer grid) and a random action sequence."""
    n = draw(st.integers(1, 6))
    m = draw(st.integers(1, 3))
    horizon = float(draw(st.integers(20, 120)))
    config = EnvConfig(
        num_customers=n, num_vehicles=m, horizon=horizon, penalty=1.5, dynamic_ratio=0.5
    )
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    ready = rng.integers(0, int(horizon), n).astype(float)
    has_tw = rng.random(n) < 0.6
    due = np.where(has_tw, np.minimum(ready + rng.integers(5, 40, n), horizon), horizon)
    ready = np.where(has_tw, ready, 0.0)
    instance = SimpleNamespace(
        depot_xy=rng.integers(0, 20, 2).astype(float),
        customer_xy=rng.integers(0, 20, (n, 2)).astype(float),
        ready=ready,
        due=due,
        service=rng.integers(0, 10, n).astype(float),
        has_tw=has_tw,
        price=np.full(n, 2.0),
        reveal=np.where(rng.random(n) < 0.5, rng.integers(0, int(horizon), n), 0).astype(float),
        speed=np.clip(rng.normal(1.0, 0.2, (m, n + 1)), 0.1, None),
    )
    k1 = draw(st.integers(0, m - 1))
    k2 = draw(st.integers(1, n))
    actions = draw(st.lists(st.integers(-1, n + 1), min_size=0, max_size=3 * config.max_steps))
    return config, instance, k1, k2, actions


@settings(max_examples=200, deadline=None)
@given(episodes())
def test_random_episode_invariants(episode):
    config, instance, k1, k2, actions = episode
    env = ReferenceEnv(config, instance, k1, k2)
    obs = env.reset()
    rewards = [env.last_reward]
    times = [env.time]
    actions = iter(actions)
    while not env.done:
        # Mostly valid actions (a random observed slot), sometimes the raw drawn node.
        raw = next(actions, None)
        if raw is None or raw % 2 == 0:
            slots = np.flatnonzero(obs["action_mask"])
            slot = slots[(raw or 0) % len(slots)]
            node = 0 if slot == 0 else int(obs["customer_nodes"][slot - 1])
            expect_invalid = False
        else:
            node = raw
            expect_invalid = not (node == 0 or node in obs["customer_nodes"][obs["customer_mask"]])
        obs, reward, done, invalid = env.step(node)
        assert invalid == expect_invalid and done == env.done
        rewards.append(reward)
        times.append(env.time)
        assert env.step_count <= config.max_steps
        assert obs["action_mask"][0]
        pending = np.flatnonzero(env.status == PENDING) + 1
        assert set(obs["customer_nodes"][obs["customer_mask"]]) <= set(pending)
        assert obs["customer_mask"].sum() == min(k2, len(pending))
        assert obs["vehicle_mask"].sum() == k1
    assert env.total_reward == pytest.approx(sum(rewards))
    assert not np.isin(env.status, (HIDDEN, PENDING)).any()
    assert all(a <= b for a, b in itertools.pairwise(times))
    n = config.num_customers
    assert -n * config.penalty - 1e-9 <= env.total_reward <= 2.0 * n + 1e-9
    check_total(env)
