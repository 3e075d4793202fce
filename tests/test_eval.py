"""Evaluation: the k-sweep (common instances, TV distance, confidence intervals), the
hindsight reference and its replay, and the instance files.

One small sweep (N = 8, M = 3, 12 instances; module fixture) serves the sweep tests: the
PO policy program is compiled once and shared by the two runs in it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY_CONFIG

from jaxvrp import EXPIRED, SERVED, VRPTW, EnvConfig, heuristic_policies, rollout
from jaxvrp.env.reference import ReferenceEnv
from jaxvrp.eval import (
    EXPERT,
    fixed_instances,
    k_grid,
    load_for,
    node_probabilities,
    sweep_instances,
    tv_distance,
)
from jaxvrp.eval.hindsight import RoutePolicy, replay, routes_array
from jaxvrp.eval.stats import mean_ci

SMALL = EnvConfig(num_customers=8, num_vehicles=3)
NUM = 12
SEED = 7


@pytest.fixture(scope="module")
def small_sweep():
    instances = fixed_instances(SMALL, NUM, SEED)
    po = load_for("cpu-macopo-k20", SMALL, "macopo")
    same_as_expert = load_for("cpu-expert", SMALL, "expert as PO policy")
    expert = load_for("cpu-expert", SMALL, EXPERT)
    views = k_grid(SMALL, [2, 8])
    # Re-tracing guard: the evaluators (one function, counted together by chex) trace
    # once per compiled program, not once per view: five programs (the expert's, the PO
    # program both policies share, three heuristics) for the grid's views.
    from jaxvrp.eval import sweep as sweep_module

    make, programs = sweep_module.make_evaluator, {}
    chex.clear_trace_counter()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sweep_module, "_PROGRAMS", programs)
        mp.setattr(
            sweep_module,
            "make_evaluator",
            lambda *a, **kw: chex.assert_max_traces(make(*a, **kw), n=5),
        )
        result = sweep_instances(
            "small", SMALL, instances, [po, same_as_expert], expert, views=views, progress=False
        )
    assert len(programs) == 5 and len(views) == 4  # a trace per view would make 8 or more
    return instances, views, result


def _row(result, method, k1, k2):
    """The row of a method at a view (the full view sits on both axes: the first)."""
    return next(r for r in result.rows if r["method"] == method and (r["k1"], r["k2"]) == (k1, k2))


def test_mean_ci_on_a_known_sample():
    mean, half = mean_ci([1.0, 2.0, 3.0, 4.0, 5.0])
    # s = sqrt(2.5), half-width = 1.96 * s / sqrt(5)
    assert mean == 3.0
    assert half == pytest.approx(1.959963984540054 * math.sqrt(2.5) / math.sqrt(5), rel=1e-12)
    assert mean_ci([4.0]) == (4.0, 0.0)
    with pytest.raises(ValueError, match="empty"):
        mean_ci([])


def test_tv_distance_over_node_ids_on_a_hand_computed_case():
    # PO policy: slots (depot, node 3, node 1, unfilled); the expert sees nodes 0..3.
    masked = jnp.finfo(jnp.float32).min
    po_logits = jnp.log(jnp.array([0.2, 0.5, 0.3, 1.0]))
    po_logits = po_logits.at[3].set(masked)
    p = node_probabilities(po_logits, jnp.array([0, 3, 1, 0]), 4)
    np.testing.assert_allclose(p, [0.2, 0.3, 0.0, 0.5], atol=1e-6)
    q = node_probabilities(jnp.log(jnp.array([0.1, 0.2, 0.3, 0.4])), jnp.arange(4), 4)
    # |0.2-0.1| + |0.3-0.2| + |0-0.3| + |0.5-0.4| = 0.6; half of it. The expert's 0.3 on
    # node 2, which the PO policy cannot see, counts in full.
    assert float(tv_distance(p, q)) == pytest.approx(0.3, abs=1e-6)
    assert float(tv_distance(q, q)) == 0.0


def test_k_grid_spans_both_axes_and_rejects_k2_outside_its_range():
    views = k_grid(SMALL, [2, 8])
    assert [(v.axis, v.k1, v.k2) for v in views] == [
        ("k1", 1, 8), ("k1", 2, 8), ("k2", 2, 2), ("k2", 2, 8)
    ]  # fmt: skip
    assert [v.k2 for v in k_grid(EnvConfig()) if v.axis == "k2"] == list(range(5, 51, 5))
    with pytest.raises(ValueError, match=r"k2 values must be ints in \[1, 8\]"):
        k_grid(SMALL, [0, 3])
    with pytest.raises(ValueError, match="k2 values"):
        k_grid(SMALL, [9])


def test_every_method_and_view_plays_the_same_instances(small_sweep):
    instances, views, result = small_sweep
    again = fixed_instances(SMALL, NUM, SEED)
    assert all(jax.tree.leaves(jax.tree.map(jnp.array_equal, instances, again)))
    other = fixed_instances(SMALL, NUM, SEED + 1)
    assert not jnp.array_equal(instances.speed, other.speed)
    full = (SMALL.num_vehicles - 1, SMALL.num_customers)
    # The expert's parameters as a PO policy at the full view play the expert's episodes:
    # the two methods ran on the same instances, speeds included.
    np.testing.assert_array_equal(
        result.rewards[("small", "expert as PO policy", *full)],
        result.rewards[("small", EXPERT, *full)],
    )
    # The heuristics read no vehicles, so every k1 view gives the same episodes.
    for name in ("earliest_due_feasible", "nearest_feasible"):
        first = result.rewards[("small", name, 1, SMALL.num_customers)]
        for v in views:
            if v.axis == "k1":
                np.testing.assert_array_equal(result.rewards[("small", name, v.k1, v.k2)], first)
    # The plain NumPy reference environment, playing earliest-due on the regenerated
    # set (an independent implementation, no compile), gives the sweep's figures.
    for i in range(NUM):
        one = jax.tree.map(lambda x, i=i: np.asarray(x[i]), again)
        assert (
            numpy_earliest_due(one, 2, 2)
            == result.rewards[("small", "earliest_due_feasible", 2, 2)][i]
        )


def numpy_earliest_due(instance, k1, k2) -> float:
    """Earliest due among the customers reachable by their due time at the mean speed
    (ties: the nearer), else the depot, in the NumPy reference environment."""
    env = ReferenceEnv(SMALL, instance, k1, k2)
    obs = env.reset()
    while not env.done:
        feats, mask = obs["customer_features"], obs["customer_mask"]
        ok = mask & (feats[:, 2] / SMALL.mean_speed <= feats[:, 4])
        node = (
            obs["customer_nodes"][np.argmin(np.where(ok, feats[:, 4], np.inf))] if ok.any() else 0
        )
        obs, *_ = env.step(int(node))
    return env.total_reward


def test_tv_is_zero_for_identical_policies_and_grows_as_the_view_shrinks(small_sweep):
    _, _, result = small_sweep
    full = _row(result, "expert as PO policy", 2, 8)
    assert full["tv_mean"] < 1e-5 and full["tv_max"] < 1e-4
    narrow = _row(result, "expert as PO policy", 2, 2)
    assert narrow["tv_mean"] > 0.05
    for r in result.rows:
        if "tv_mean" in r:
            assert 0.0 <= r["tv_mean"] <= r["tv_max"] <= 1.0 + 1e-6


def test_rows_hold_counts_that_add_up_and_the_ratio_to_the_expert(small_sweep):
    _, _, result = small_sweep
    # the expert's mean from its per-instance rewards, not from its row
    expert_mean = float(np.mean(result.rewards[("small", EXPERT, 2, 8)]))
    for r in result.rows:
        # reward = served - late - expired with price = penalty = 1
        assert r["mean"] == pytest.approx(r["served"] - r["late"] - r["expired"], abs=1e-4)
        assert r["served"] + r["late"] + r["expired"] == pytest.approx(SMALL.num_customers)
        mean = float(np.mean(result.rewards[(r["set"], r["method"], r["k1"], r["k2"])]))
        assert r["mean"] == pytest.approx(mean, abs=1e-5)
        assert r["ratio_to_expert"] == pytest.approx(mean / expert_mean, rel=1e-5)
        # greedy decoding everywhere (samples = 1); the heuristics are rules
        assert r["decoding"] == ("rule" if r["kind"] == "baseline" else "greedy")
    assert {r["kind"] for r in result.rows} == {"expert", "policy", "baseline"}
    # one compiled program for both runs of the same model (and the PO view)
    timings = {t["method"]: t for t in result.timings}
    assert timings["expert as PO policy"]["program"] == timings["macopo"]["program"]
    assert timings[EXPERT]["program"] != timings["macopo"]["program"]  # the FO view's own


# ------------------------------------------------------------------ hindsight


def test_route_replay_scores_hand_made_plans_of_one_trip_and_of_two(tiny_instance):
    """On the tiny instance (speed 1, depot (0, 0)), one batch of two plans.

    One trip a vehicle, v0: [3, 2, 1]; v1: [4]. t=0 v0 -> 3 (10 km, due 20): served,
    free at 14. t=0 v1 at the depot, its customer 4 still hidden (reveal 30): waits
    until 30. t=14: 2 (due 8) has expired, so v0 skips it for 1 (5 km, ready 10, due
    50): served at 19, free at 24. t=24 v0, route done: back to the depot (5 km), then
    waits for the reveal at 30 and finishes. t=30 v1 -> 4: served; nothing is left.
    Reward 3 - 1 (the expiry) = 2.

    Trips, v0: [1 | 4] (a 0 between them); v1: [3]. t=0 v0 -> 1 (5 km, ready 10):
    served at 10, free at 15; t=0 v1 -> 3: served at 10, free at 14. t=14 v1, route
    done: back to the depot (10 km). t=15 v0: back to the depot between its trips
    (5 km). t=20 v0 at the depot: 4 is hidden until 30, wait. t=24 v1 waits too. t=30
    v0 (the lower index of the tie) -> 4: served; nothing is left. Reward 2. (One trip
    [1, 4] would have kept v0 at the depot until 30.)
    """
    one = routes_array([[3, 2, 1], [4]], TINY_CONFIG.num_customers)
    assert one.shape == (2, TINY_CONFIG.num_customers + 1)
    two = routes_array([[1, 0, 4], [3]], TINY_CONFIG.num_customers, trips=True)
    assert two.shape == (2, 2 * TINY_CONFIG.num_customers)
    routes = np.stack([np.pad(one, ((0, 0), (0, two.shape[1] - one.shape[1]))), two])
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), tiny_instance)
    out = replay(TINY_CONFIG, batch, routes)
    np.testing.assert_array_equal(out["reward"], [2.0, 2.0])
    for name, want in (("served", 3), ("late", 0), ("expired", 1), ("invalid", 0)):
        np.testing.assert_array_equal(out[name], [want, want])
    env = VRPTW(TINY_CONFIG)
    policy = RoutePolicy(jnp.asarray(routes))
    states, timesteps = jax.vmap(lambda i: env.init(i, 1, 4))(batch)
    final, _, traj = rollout(
        env, policy, jax.random.key(0), states, timesteps, policy.init_carry(states)
    )
    want = {
        "one trip": ([3, 0, 1, 0, 0, 0, 4], [0, 1, 0, 0, 0, 0, 1], [0, 0, 14, 24, 29, 30, 30]),
        "two trips": ([1, 3, 0, 0, 0, 0, 4], [0, 1, 1, 0, 0, 1, 0], [0, 0, 14, 15, 20, 24, 30]),
    }
    for b, (action, vehicle, clock) in enumerate(want.values()):
        assert final.status[b].tolist() == [SERVED, EXPIRED, SERVED, SERVED]
        live = traj.valid[b]
        assert traj.action[b][live].tolist() == action
        assert traj.vehicle[b][live].tolist() == vehicle
        np.testing.assert_allclose(traj.time[b][live], clock)


def test_pyvrp_plans_keep_every_window_in_the_environment(tmp_path):
    pytest.importorskip("pyvrp")
    from jaxvrp.eval.hindsight import cached_hindsight_reference

    cfg = EnvConfig(num_customers=8, num_vehicles=2, dynamic_ratio=0.5)
    instances = fixed_instances(cfg, 4, 3)
    cache = tmp_path / "hindsight.npz"
    out = cached_hindsight_reference(cache, cfg, instances, 0.05, progress=False)
    again = cached_hindsight_reference(cache, cfg, instances, 0.05, progress=False)
    assert again["cached"] and "cached" not in out
    np.testing.assert_array_equal(again["routes"], out["routes"])
    np.testing.assert_array_equal(again["reward"], out["reward"])  # replayed, not stored
    assert out["feasible"].all()
    dearer = dataclasses.replace(cfg, penalty=2.0)  # another problem: solved again
    assert "cached" not in cached_hindsight_reference(
        cache, dearer, instances, 0.05, progress=False
    )
    other = fixed_instances(cfg, 4, 4)  # other instances: solved again, not read back
    assert "cached" not in cached_hindsight_reference(cache, cfg, other, 0.05, progress=False)
    assert out["late"].sum() == 0 and out["invalid"].sum() == 0
    # every planned customer is served as planned; the rest expire
    np.testing.assert_array_equal(out["served"], (out["routes"] > 0).sum(axis=(1, 2)))
    assert np.all(out["served"] + out["expired"] == cfg.num_customers)
    assert out["seconds_per_instance"] > 0


def test_shipped_policies_reproduce_the_figures_recorded_beside_them():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    from shipped import CHECK_INSTANCES, check_rewards, recorded_checks  # release tooling

    from jaxvrp.train.checkpoint import SHIPPED, load_policy, read_config, run_path

    recorded = recorded_checks()
    reproduction = {"cpu-expert", "cpu-macopo-k1", "cpu-macopo-k2", "cpu-mapg-k1", "cpu-mapg-k2"}
    study = {"cpu-expert-m5", "cpu-expert-n100", "cpu-mixed-expert", "cpu-mixed-macopo-k2"}
    study |= {"cpu-mixed1k-expert", "cpu-mixed1k-macopo-k2"}
    assert reproduction | study | {"cpu-macopo-k20"} <= set(recorded)
    for name in reproduction | study:  # the sweep figures each reached, beside it
        figures = json.loads((SHIPPED / name / "figures.json").read_text())["evaluation"]
        assert figures["instances"] == 1000 and len(figures["mean_reward_and_ci95"]) >= 1
        assert read_config(run_path(name)).model.depot_guard  # every shipped policy: guard on
    # The other study policies load by name with their trained config; their check is not
    # replayed here (one compile each, beyond the suite's budget): check_rewards([name]).
    for name in study - {"cpu-mixed-macopo-k2"}:
        env_config, params, _ = load_policy(name)
        assert env_config == read_config(run_path(name)).stage_env
        assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(params))
    # Replayed: the reproduction's policies and the mixed-size PO policy (padded buffers).
    replayed = sorted(reproduction | {"cpu-macopo-k20", "cpu-mixed-macopo-k2"})
    again = check_rewards(replayed)
    for name in replayed:
        check = recorded[name]
        assert check["instances"] == CHECK_INSTANCES and check["decoding"] == "greedy"
        assert len(check["greedy_mean_reward"]) == 3
        for view, value in check["greedy_mean_reward"].items():
            # Greedy decoding is deterministic; the tolerance allows a tie broken the other
            # way by another CPU's float rounding (one decision in 64 episodes).
            assert abs(again[name][view] - value) <= 0.05, (name, view)


def test_stage2_takes_a_shipped_expert_by_name():
    from jaxvrp import ModelConfig, TrainConfig, make_train
    from jaxvrp.train.checkpoint import SHIPPED

    # The shipped expert's model: the small width (the cpu preset was width 32 then).
    model = ModelConfig.small(variant="fast")
    config = TrainConfig.preset("cpu", "macopo", k2_range=(20, 20), model=model)
    assert make_train(config, "cpu-expert").expert_dir == SHIPPED / "cpu-expert"


def test_best_of_s_is_labelled_as_a_choice_made_with_hindsight(tmp_path):
    from jaxvrp.eval import decoding_label
    from jaxvrp.eval.report import markdown_table, method_name, plot_sweep

    assert decoding_label("policy", 1) == "greedy"
    assert decoding_label("policy", 8) == decoding_label("expert", 8) == "best of 8 (hindsight)"
    assert decoding_label("baseline", 8) == "rule"
    base = {"set": "s", "N": 4, "M": 2, "kind": "policy", "k1": 1, "mean": 1.0, "ci95": 0.1,
            "served": 2.0, "late": 0.5, "expired": 0.5}  # fmt: skip
    rows = [
        {**base, "method": "macopo", "decoding": "best of 8 (hindsight)", "axis": "k2", "k2": k}
        for k in (1, 2)
    ] + [{**base, "method": "edd", "kind": "baseline", "decoding": "rule", "axis": "k2", "k2": 2}]
    assert method_name(rows[0]) == "macopo [best of 8 (hindsight)]"
    assert method_name(rows[2]) == "edd"
    table = markdown_table(rows)
    assert "| macopo [best of 8 (hindsight)] | 1 | 1 |" in table and "| edd | 1 | 2 |" in table
    import matplotlib.pyplot as plt

    seen = []
    original = plt.Axes.plot

    def record(self, *args, label=None, **kw):
        seen.append(label)
        return original(self, *args, label=label, **kw)

    plt.Axes.plot = record
    try:
        plot_sweep(rows, tmp_path)
    finally:
        plt.Axes.plot = original
    assert "macopo [best of 8 (hindsight)]" in seen and "edd" in seen


def test_best_of_s_samples_keeps_each_instances_best_episode():
    from jaxvrp.eval import make_evaluator

    env = VRPTW(SMALL)
    instances = fixed_instances(SMALL, 6, SEED)
    policy = heuristic_policies(SMALL)["random"]  # samples: every key plays other episodes
    k = jnp.full((6,), 2, jnp.int32)
    key = jax.random.key(3)
    best = jax.jit(make_evaluator(env, lambda _: policy, samples=3))(None, key, instances, k, k)
    single = jax.jit(make_evaluator(env, lambda _: policy))
    runs = [single(None, sub, instances, k, k) for sub in jax.random.split(key, 3)]
    rewards = np.stack([r["reward"] for r in runs])  # [S, I]
    np.testing.assert_array_equal(best["reward"], rewards.max(0))
    assert np.any(rewards.min(0) < rewards.max(0))  # the samples differ
    pick = rewards.argmax(0)
    for name in ("served", "late", "expired"):  # counts of the best episode
        np.testing.assert_array_equal(best[name], np.stack([r[name] for r in runs])[pick, range(6)])
    np.testing.assert_array_equal(best["decisions"], sum(r["decisions"] for r in runs))
    with pytest.raises(ValueError, match="samples must be an int >= 1"):
        make_evaluator(env, lambda _: policy, samples=0)


def test_sweep_config_names_the_field_of_every_bad_value():
    from jaxvrp.eval import SweepConfig

    config = SweepConfig(sizes=[20, 50], vehicles=[3, 5], views=[[1, 2]], files=None)
    assert config.sizes == (20, 50) and config.views == ((1, 2),)  # lists stored as tuples
    assert (config.fleet(0, 9), config.fleet(1, 9), SweepConfig().fleet(1, 9)) == (3, 5, 9)
    assert SweepConfig(k2=(5, 30, 10)).k2_for(20) == [5, 10]
    assert SweepConfig(hindsight=(0.5,)).hindsight_time(1) == 0.5
    hash(config)
    numpy_ints = SweepConfig(k2=np.array([5, 10]), views=[(np.int64(1), np.int32(3))])
    assert numpy_ints.k2 == (5, 10) and type(numpy_ints.k2[0]) is int  # JSON-friendly
    for kwargs, field in [
        ({"instances": 0}, "instances"),
        ({"instances": 2.5}, "instances"),
        ({"samples": True}, "samples"),
        ({"sizes": ()}, "sizes"),
        ({"sizes": (0,)}, "sizes"),
        ({"sizes": 50}, "sizes"),
        ({"vehicles": (3, 4, 5)}, "vehicles"),  # one value or one per size (two)
        ({"k2": (0,)}, "k2"),
        ({"views": ((1,),)}, "views"),
        ({"views": ((-1, 2),)}, "views"),
        ({"hindsight": (0.0,)}, "hindsight"),
        ({"hindsight": (float("nan"),)}, "hindsight"),
        ({"rolling_horizon": -1.0}, "rolling_horizon"),
        ({"rolling_horizon": 1.0, "num_devices": 2}, "rolling_horizon"),
        ({"rolling_iterations": 0}, "rolling_iterations"),
        ({"rolling_k2": (0,)}, "rolling_k2"),
        ({"workers": 0}, "workers"),
        ({"buffers": (50,)}, "buffers"),
        ({"speed_std": 0.2}, "speed_std"),  # generated instances draw their own speeds
        ({"speed_std": -0.1, "files": ("a.txt",)}, "speed_std"),
        ({"files": ()}, "files"),
        ({"files": ("a.txt",), "vehicles": (2, 3)}, "vehicles"),
        ({"labels": ("a", "a")}, "labels"),
        ({"lookahead": (0, 2)}, "lookahead"),
        ({"lookahead": (4, 0)}, "lookahead"),
        ({"lookahead": (4,)}, "lookahead"),
    ]:
        with pytest.raises(ValueError, match=field):
            SweepConfig(**kwargs)


def test_jaxvrp_evaluate_has_one_option_per_sweep_config_field():
    import dataclasses

    from jaxvrp.cli import build_parser, sweep_config_from_args
    from jaxvrp.eval import SweepConfig

    parser = build_parser()
    args = parser.parse_args(["evaluate", "run"])
    assert sweep_config_from_args(args) == SweepConfig()  # no option: every default
    dests = {dest.removeprefix("sweep__") for dest in args.fields}
    assert dests == {f.name for f in dataclasses.fields(SweepConfig)}
    argv = ["evaluate", "run", "--sizes", "20", "30", "--vehicles", "4", "--views", "1:2", "3:20"]
    argv += ["--file", "x.txt", "--speed-std", "0.1", "--no-baselines", "--hindsight", "0.5"]
    argv += ["--label", "mine", "--buffers", "40", "8", "--rolling-iterations", "3"]
    config = sweep_config_from_args(parser.parse_args([*argv, "--lookahead", "16:all"]))
    assert config == SweepConfig(
        sizes=(20, 30), vehicles=(4,), views=((1, 2), (3, 20)), files=("x.txt",),
        speed_std=0.1, baselines=False, hindsight=(0.5,), labels=("mine",),
        buffers=(40, 8), rolling_iterations=3, lookahead=(16, None),
    )  # fmt: skip
    assert sweep_config_from_args(parser.parse_args(["evaluate", "r", "--lookahead", "4:2"])) == (
        SweepConfig(lookahead=(4, 2))
    )
    for bad, flag in [(["--views", "1-2"], "--views: "),
                      (["--num-vehicles", "x"], "--num-vehicles: "),
                      (["--lookahead", "4"], "--lookahead: ")]:  # fmt: skip
        with pytest.raises(ValueError, match=flag):  # the option named as it is typed
            sweep_config_from_args(parser.parse_args(["evaluate", "run", *bad]))


def test_default_expert_is_the_one_a_run_was_trained_against(tmp_path):
    from jaxvrp.eval import default_expert

    assert default_expert("cpu-macopo-k2") == "cpu-expert"  # shipped: by its name
    assert default_expert("cpu-expert") == "cpu-expert"  # an expert run is its own
    import shutil

    from jaxvrp.train.checkpoint import run_path

    run = tmp_path / "macopo"
    shutil.copytree(run_path("cpu-macopo-k2"), run)
    info = json.loads((run / "run.json").read_text())
    (run / "run.json").write_text(json.dumps({**info, "expert_dir": str(tmp_path / "gone")}))
    assert default_expert(str(run)) is None  # its expert no longer exists


def test_sweep_with_lookahead_labels_it_and_runs_it_in_chunks_as_one_batch():
    from jaxvrp import make_lookahead_policy
    from jaxvrp.eval import make_evaluator
    from jaxvrp.eval import sweep as sweep_module
    from jaxvrp.eval.grid import View

    instances = fixed_instances(SMALL, 5, SEED)
    full = View("full", 2, 8)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sweep_module, "_PROGRAMS", {})
        mp.setattr(sweep_module, "LOOKAHEAD_LANES", 8)  # 2 x 2 lanes each: chunks of 2
        result = sweep_instances(
            "s", SMALL, instances, [], views=[full], lookahead=(2, 2), progress=False, seed=4
        )
    (row,) = [r for r in result.rows if r["method"] == "earliest_due_feasible + lookahead"]
    assert row["decoding"] == "lookahead (2 scenarios, 2 candidates)" and row["kind"] == "lookahead"
    from jaxvrp.eval.report import method_name

    assert method_name(row) == "earliest_due_feasible + lookahead (2 scenarios, 2 candidates)"
    env = VRPTW(SMALL)
    policy = make_lookahead_policy(env, heuristic_policies(SMALL)["earliest_due_feasible"], 2, 2)
    k = jnp.full((5,), 2, jnp.int32), jnp.full((5,), 8, jnp.int32)
    whole = jax.jit(make_evaluator(env, lambda _: policy))(None, jax.random.key(4), instances, *k)
    np.testing.assert_array_equal(
        result.rewards[("s", "earliest_due_feasible + lookahead", 2, 8)], whole["reward"]
    )


# ------------------------------------------------------------------ reports


@pytest.fixture(scope="module")
def file_sweep_result(tmp_path_factory):
    """The tiny Solomon file (3 customers, 2 vehicles: one instance) swept with the
    expert itself among the runs: every row a single instance, the full view (1, 3) on
    both axes of the grid (k2 in 1, 3)."""
    from test_instance_files import SOLOMON

    from jaxvrp.eval import k_sweep

    path = tmp_path_factory.mktemp("files") / "tiny.txt"
    path.write_text(SOLOMON)
    runs = ["cpu-expert", "cpu-macopo-k20"]  # the first's default expert: itself
    return k_sweep(
        runs, files=(str(path),), vehicles=(2,), k2=(1, 3), baselines=False, progress=False
    )


def test_a_single_instance_has_no_confidence_interval_in_the_tables(file_sweep_result, tmp_path):
    from jaxvrp.eval.report import markdown_table, summary_table, write_sweep

    rows = file_sweep_result.rows
    assert {(r["instances"], r["ci95"]) for r in rows} == {(1, 0.0)}  # JSON / CSV: 0 kept
    for table in (markdown_table(rows), summary_table(rows)):
        assert "+-" not in table and "| n/a |" in table
    paths = write_sweep(file_sweep_result, tmp_path, {"files": ["tiny.txt"]})
    assert "| n/a |" in (tmp_path / "sweep.md").read_text()
    csv_rows = (tmp_path / "sweep.csv").read_text().splitlines()
    assert csv_rows[0].endswith(",instances") and csv_rows[1].endswith(",1")
    # the plots take the empty bands
    assert {p.name for p in paths} >= {"fig4_k1_tiny.png", "fig5_k2_tiny.png", "tv_tiny.png"}
    # several instances: the half-width
    row = {**rows[0], "instances": 12, "ci95": 0.25}
    assert "| +-0.25 |" in markdown_table([row])


def test_the_full_view_is_run_once_and_listed_once(file_sweep_result, small_sweep):
    from jaxvrp.eval.report import markdown_table

    # A file: the view (M-1, N) = (1, 3) is on both axes; generated: (2, 8).
    for result, name, full, views in (
        (file_sweep_result, "cpu-macopo-k20", (1, 3), 2),
        (small_sweep[2], "macopo", (2, 8), 3),
    ):
        set_name = result.rows[0]["set"]
        at_full = [r for r in result.rows if r["method"] == name and (r["k1"], r["k2"]) == full]
        assert {r["axis"] for r in at_full} == {"k1", "k2"}  # each plot has the point
        assert at_full[0]["mean"] == at_full[1]["mean"]
        (timing,) = [t for t in result.timings if t["method"] == name]
        assert timing["views_run"] == views  # evaluated once
        table = markdown_table(result.rows)
        assert table.count(f"| {set_name} | {name} | {full[0]} | {full[1]} |") == 1
        distinct = {(r["method"], r["k1"], r["k2"]) for r in result.rows}
        assert len(table.splitlines()) == 2 + len(distinct) < 2 + len(result.rows)


def test_a_run_that_is_the_expert_is_listed_once_as_the_expert(file_sweep_result):
    from jaxvrp.eval.config import SweepConfig
    from jaxvrp.eval.protocol import _plan
    from jaxvrp.eval.runs import same_run
    from jaxvrp.train.checkpoint import run_path

    # the expert run at the full view (M-1, N) = (1, 3) is the FO expert's row alone;
    # at its other views (the expert with a restricted view) it keeps its name, and it
    # has no TV distance to itself
    rows = file_sweep_result.rows
    assert {r["method"] for r in rows} == {EXPERT, "cpu-expert", "cpu-macopo-k20"}
    (expert,) = [r for r in rows if r["method"] == EXPERT]
    assert "tv_mean" not in expert and expert["axis"] == "full"
    own = [r for r in rows if r["method"] == "cpu-expert"]
    assert {(r["k1"], r["k2"]) for r in own} == {(1, 1)}
    assert all("tv_mean" not in r for r in own)
    assert all("tv_mean" in r for r in rows if r["method"] == "cpu-macopo-k20")
    # by name or by directory, with its label
    assert same_run(str(run_path("cpu-expert")), "cpu-expert")
    assert not same_run("cpu-macopo-k20", "cpu-expert")
    config = SweepConfig(labels=("mine", "expert run"), expert="cpu-expert")
    plan = _plan(["cpu-macopo-k20", str(run_path("cpu-expert"))], config, None)
    assert plan.labels == ("mine", "expert run") and plan.is_expert == (False, True)
    only = _plan(["cpu-expert"], SweepConfig(), None)
    assert (only.is_expert, only.expert, only.first) == ((True,), "cpu-expert", "cpu-expert")


def test_summary_table_has_a_line_per_set_and_method(small_sweep, file_sweep_result):
    from jaxvrp.eval.report import summary_table

    rows = small_sweep[2].rows
    lines = summary_table(rows).splitlines()
    methods = list(dict.fromkeys(r["method"] for r in rows))
    assert len(lines) == 2 + len(methods) == 8  # expert, two runs, three heuristics
    assert "lowest at another view" in lines[0] and "hindsight" not in lines[0]
    (line,) = [ln for ln in lines if ln.startswith("| small | macopo |")]
    full = _row(small_sweep[2], "macopo", 2, 8)
    low = min((r for r in rows if r["method"] == "macopo"), key=lambda r: r["mean"])
    assert line.startswith(f"| small | macopo | 2 | 8 | {full['mean']:.2f} | +-")
    assert f"| {full['ratio_to_expert']:.3f} |" in line
    assert line.endswith(f"| {low['mean']:.2f} at ({low['k1']}, {low['k2']}) |")
    (line,) = [ln for ln in lines if ln.startswith(f"| small | {EXPERT} |")]
    assert line.endswith("| 1.000 |  |")  # one view: no other
    lines = summary_table(file_sweep_result.rows).splitlines()
    assert len(lines) == 5 and all("| n/a |" in ln for ln in lines[2:])
