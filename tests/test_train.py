"""Training end to end (SPEC sections 5 and 7): learning in both stages, MAPG without an
expert, exact resumption after kill -9, the config and checkpoint errors, load_policy,
the command line and the plots.

One short stage-1 run and one short MACOPO run (module fixtures) serve most tests, on a
tiny instance distribution; the compiled programs are shared through XLA's persistent
cache with the subprocesses of the kill-and-resume test.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvrp import (
    VRPTW,
    EnvConfig,
    ModelConfig,
    PolicyModel,
    batch_reset,
    load_policy,
    make_greedy_policy,
    make_nearest_feasible,
    random_policy,
    rollout,
)
from jaxvrp.cli import build_parser, config_from_args, main
from jaxvrp.train import TrainConfig, load_run, make_train, make_train_fn, read_metrics
from jaxvrp.train import checkpoint as ckpt
from jaxvrp.train.plots import plot_runs
from jaxvrp.train.stages import Stage

# One xdist worker runs this whole module (pyproject: --dist loadgroup), so the module
# fixtures train once.
pytestmark = [
    pytest.mark.xdist_group("train"),
    # orbax leaves the reads of a damaged store's other arrays unawaited; they surface
    # as unraisable-exception warnings in whichever test runs next: noise, not failures
    pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning"),
    pytest.mark.filterwarnings("ignore:coroutine .* was never awaited:RuntimeWarning"),
]

N, M = 10, 3
EXPERT_ARGS = [
    "train", "--stage", "expert", "--preset", "cpu",
    "--env.num-customers", str(N), "--env.num-vehicles", str(M),
    "--model.embed-dim", "32", "--model.ff-dim", "64",  # the small width: fast tests
    "--batch-size", "64", "--iterations", "40", "--chunk-iterations", "10",
    "--checkpoint-every", "1", "--seed", "0",
]  # fmt: skip
# A target below the divergence of the first iterations, so that beta1 rises first.
MACOPO_OVERRIDES = {"k2_range": (3, 4), "iterations": 30, "seed": 4, "target_divergence": 0.1}


def _config(args, out):
    return config_from_args(build_parser().parse_args([*args, "--out", str(out)]))


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    """XLA's persistent compilation cache, shared with the subprocesses below: the
    suite's own (conftest), else one for this module."""
    if jax.config.jax_compilation_cache_dir:
        yield Path(jax.config.jax_compilation_cache_dir)
        return
    path = tmp_path_factory.mktemp("xla-cache")
    jax.config.update("jax_compilation_cache_dir", str(path))
    yield path
    jax.config.update("jax_compilation_cache_dir", None)


@pytest.fixture(scope="module")
def expert_run(tmp_path_factory, cache_dir):
    out = tmp_path_factory.mktemp("runs") / "expert"
    config = _config(EXPERT_ARGS, out)
    trainer = make_train(config)
    initial = trainer.init_state().params
    final = trainer.run(out, progress=False)
    return out, config, initial, final


@pytest.fixture(scope="module")
def macopo_run(expert_run):
    expert_dir, expert_config, _, _ = expert_run
    out = expert_dir.parent / "macopo"
    config = TrainConfig(**{**expert_config.__dict__, "stage": "macopo", **MACOPO_OVERRIDES})
    make_train(config, expert_dir).run(out, progress=False)
    return out, config


@pytest.fixture(scope="module")
def eval_fns():
    """Greedy rollouts of a parameter set (one compile) and of the random policy on the
    same 256 fixed instances, FO view."""
    env_config = EnvConfig(num_customers=N, num_vehicles=M)
    env = VRPTW(env_config)
    model = PolicyModel.create(ModelConfig.small(variant="fast"), env_config)
    states, timesteps = batch_reset(env, jax.random.key(99), 256, M - 1, N)

    @jax.jit
    def greedy(params):
        policy = make_greedy_policy(model, params, record_logits=False)
        final, _, _ = rollout(
            env, policy, jax.random.key(0), states, timesteps, policy.init_carry(states)
        )
        return final.total_reward.mean()

    @functools.cache
    @jax.jit
    def baselines():  # the random policy's and the nearest-feasible rule's, one program
        rule = make_nearest_feasible(env_config)
        rewards = []
        for policy in (random_policy, rule):
            final, _, _ = rollout(env, policy, jax.random.key(0), states, timesteps)
            rewards.append(final.total_reward.mean())
        return rewards

    return greedy, lambda: baselines()[0], lambda: baselines()[1]


# ---------------------------------------------------------------- learning


def test_stage1_raises_the_greedy_reward_above_its_start_and_the_random_policy(
    expert_run, eval_fns
):
    out, config, initial, final = expert_run
    assert config.model == ModelConfig.small(variant="fast") and config.batch_size == 64
    greedy, random, nearest = eval_fns
    start, trained, rand = float(greedy(initial)), float(greedy(final.params)), float(random())
    # On N = 10 the total reward lies in [-10, 10]; 40 iterations of 64 episodes.
    near = float(nearest())
    assert trained > start + 2.0, (start, trained)
    assert trained > rand + 2.0, (rand, trained)
    assert trained > near + 1.0, (near, trained)  # ahead of the nearest-feasible rule
    rows = read_metrics(out)
    assert [r["iteration"] for r in rows] == list(range(1, 41))
    first, last = (
        np.mean([r["reward"] for r in rows[:5]]),
        np.mean([r["reward"] for r in rows[-5:]]),
    )
    assert last > first + 1.5
    assert all(r["beta1"] == 0 for r in rows) and "kl" not in rows[0]


def test_stage2_macopo_brings_the_policy_closer_to_the_expert(macopo_run):
    out, config = macopo_run
    # Its greedy PO policy (k2 = 4 of 10 customers) beats random actions on the same view.
    run = load_run(out)
    env, model, params = VRPTW(run.env_config), run.model, run.params
    states, timesteps = batch_reset(env, jax.random.key(98), 256, M - 1, 4)

    @jax.jit
    def both(params):
        policy = make_greedy_policy(model, params, record_logits=False)
        carry = policy.init_carry(states)
        greedy = rollout(env, policy, jax.random.key(0), states, timesteps, carry)[0]
        rand = rollout(env, random_policy, jax.random.key(0), states, timesteps)[0]
        return greedy.total_reward.mean(), rand.total_reward.mean()

    trained, rand = map(float, both(params))
    assert trained > rand + 1.0, (rand, trained)
    rows = read_metrics(out)
    assert len(rows) == config.iterations
    kl = np.array([r["kl"] for r in rows])
    assert kl[-5:].mean() < 0.7 * kl[:5].mean(), kl
    for r in rows:
        assert np.isfinite([r["loss"], r["beta1"], r["entropy"]]).all()
    # k2 <= 4 of 10 customers: the expert often prefers a customer the PO view lacks.
    assert np.mean([r["expert_mass_outside"] for r in rows]) > 0.01
    beta = np.array([r["beta1"] for r in rows])
    # beta1 rises while the divergence stays above its target (Adam's steps keep the
    # sign of gradients that all agree); the falling side is pinned in test_losses.
    above = np.flatnonzero(kl <= config.target_divergence)
    run = len(kl) if above.size == 0 else int(above[0])
    assert run >= 2, kl
    assert np.all(np.diff(beta[: run + 1]) > 0), beta[: run + 1]


def test_mapg_never_calls_the_expert_and_macopo_does(monkeypatch):
    config = TrainConfig.preset(
        "cpu", "mapg", env=EnvConfig(num_customers=N, num_vehicles=M), batch_size=4
    )
    calls = []

    def spy(self, *args):
        calls.append(self.config.stage)
        raise AssertionError("the expert was called")

    monkeypatch.setattr(Stage, "expert_log_probs", spy)
    trainer = make_train(config)
    assert trainer.stage.expert is None and trainer.expert_params is None
    state = trainer.init_state()
    jax.eval_shape(trainer.stage.update, state, None)  # traces one iteration
    assert calls == []
    macopo = Stage.create(
        TrainConfig(**{**config.__dict__, "stage": "macopo"}), trainer.stage.model
    )
    with pytest.raises(AssertionError, match="expert was called"):
        jax.eval_shape(macopo.update, state, state.params)
    assert calls == ["macopo"]


# ---------------------------------------------------------------- the loss, by hand


class _FixedModel:
    """A stand-in for the policy network: fixed logits and values, whatever the input."""

    def __init__(self, logits, values):
        self.logits, self.values = jnp.asarray(logits), jnp.asarray(values)

    def apply_batch(self, *args, **kw):
        return self.logits, self.values


def _hand_batch():
    """One episode of 3 steps (2 live): rewards 1, 2; chosen slots 0, 1; 3 action slots."""
    mask = jnp.ones((1, 3, 3), bool)
    obs = type("Obs", (), {"action_mask": mask})()
    traj = type("Traj", (), {})()
    traj.valid = jnp.asarray([[True, True, False]])
    traj.reward = jnp.asarray([[1.0, 2.0, 0.0]])
    traj.info = {"slot": jnp.asarray([[0, 1, 0]])}
    traj.action = traj.info["slot"]  # stage 1 scores the chosen node (here = the slot)
    traj.observation, traj.state = obs, None
    return traj


@pytest.mark.parametrize("stage_name", ["expert", "macopo"])
def test_the_loss_is_composed_as_the_spec_writes_it(stage_name):
    config = TrainConfig.preset(
        "cpu", stage_name, env=EnvConfig(num_customers=N, num_vehicles=M), batch_size=1,
        return_scale=10.0, beta2=0.5, normalize_advantages=False, divergence="kl",
    )  # fmt: skip
    stage = Stage.create(config, PolicyModel.create(config.model, config.stage_env))
    # uniform pi over 3 slots; values V = 0.1, 0.2 (the critic predicts R / return_scale)
    fixed = _FixedModel(jnp.zeros((1, 3, 3)), jnp.asarray([[0.1, 0.2, 0.0]]))
    stage = dataclasses.replace(stage, model=fixed)
    log_mu = None
    if stage_name == "macopo":  # mu~ = (1, 0, 0): H(mu~ || pi) = log 3, KL = log 3
        log_mu = jnp.log(jnp.asarray([[[1.0, 1e-30, 1e-30]] * 3]))
    beta1 = jnp.asarray(0.7)
    loss, m = stage.loss(None, None, _hand_batch(), log_mu, beta1)
    # returns R = 3, 2; advantages R - 10 V = 2, 0; pg = -mean(log(1/3) A) = log 3
    assert float(m["pg_loss"]) == pytest.approx(np.log(3.0), rel=1e-6)
    # value error against R / 10 = 0.3, 0.2: (0.2^2 + 0) / 2
    assert float(m["value_loss"]) == pytest.approx(0.02, rel=1e-5)
    expected = np.log(3.0) + 0.5 * 0.02
    if stage_name == "macopo":
        assert float(m["cross_entropy"]) == pytest.approx(np.log(3.0), rel=1e-5)
        expected += 0.7 * np.log(3.0)
    assert float(loss) == float(m["loss"]) == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("baseline", ["shared", "both"])
def test_the_shared_baselines_enter_the_loss_as_written(baseline):
    config = TrainConfig.preset(
        "cpu", "expert", env=EnvConfig(num_customers=N, num_vehicles=M), batch_size=2,
        rollouts_per_instance=2, baseline=baseline, return_scale=10.0, beta2=0.5,
        normalize_advantages=False,
    )  # fmt: skip
    # two episodes of one instance, uniform pi over 3 slots: rewards 1, 2 | 1 (G = 3 | 1)
    fixed = _FixedModel(jnp.zeros((2, 3, 3)), jnp.asarray([[0.1, 0.2, 0.0], [0.3, 0.0, 0.0]]))
    stage = dataclasses.replace(Stage.create(config), model=fixed)
    traj = _hand_batch()
    traj.valid = jnp.asarray([[True, True, False], [True, False, False]])
    traj.reward = jnp.asarray([[1.0, 2.0, 0.0], [1.0, 0.0, 0.0]])
    traj.action = jnp.asarray([[0, 1, 0], [2, 0, 0]])
    loss, m = stage.loss(None, None, traj, None, jnp.asarray(0.0))
    if baseline == "shared":  # A = G - the other's G: +2, +2 | -2
        adv = np.array([2.0, 2.0, -2.0])
    else:  # R - 10 V - (the other's G - 10 V_0): 3-1-(1-3), 2-2-(1-3) | 1-3-(3-1)
        adv = np.array([4.0, 2.0, -4.0])
    assert float(m["pg_loss"]) == pytest.approx(np.log(3.0) * adv.mean(), rel=1e-5)
    # the critic still learns R / 10: (0.3-0.1)^2, (0.2-0.2)^2, (0.1-0.3)^2
    assert float(m["value_loss"]) == pytest.approx(0.08 / 3, rel=1e-4)
    assert float(loss) == pytest.approx(float(m["pg_loss"]) + 0.5 * 0.08 / 3, rel=1e-5)


def test_shared_rollouts_play_each_instance_k_times_under_the_map_symmetries():
    config = TrainConfig.preset(
        "cpu", "mapg", env=EnvConfig(num_customers=N, num_vehicles=M), batch_size=16,
        rollouts_per_instance=8, augment=True, baseline="both", k2_range=(3, 6),
        model=ModelConfig.small(variant="fast", embed_dim=32, ff_dim=64),
    )  # fmt: skip
    stage = Stage.create(config)
    instances, k1, k2 = jax.jit(stage.instances)(jax.random.key(0), jax.random.key(1))
    chex.assert_shape(instances.customer_xy, (16, N, 2))
    g = config.env.grid_size
    for i in range(2):  # 2 instances, each 8 consecutive copies
        rows = slice(8 * i, 8 * i + 8)
        first = jax.tree.map(lambda x, i=i: x[8 * i], instances)
        for name in ("ready", "due", "service", "has_tw", "price", "reveal", "speed"):
            np.testing.assert_array_equal(
                getattr(instances, name)[rows], getattr(first, name)[None].repeat(8, 0)
            )
        assert len(set(np.asarray(k1[rows]))) == 1 and len(set(np.asarray(k2[rows]))) == 1
        xy = np.concatenate([instances.depot_xy[rows, None], instances.customer_xy[rows]], 1)
        images = {tuple(x.ravel()) for x in xy}
        assert len(images) == 8  # eight different maps
        x, y = xy[0, :, 0], xy[0, :, 1]
        expected = [(x, y), (g - x, y), (x, g - y), (g - x, g - y),
                    (y, x), (g - y, x), (y, g - x), (g - y, g - x)]  # fmt: skip
        for j, (ex, ey) in enumerate(expected):
            np.testing.assert_array_equal(xy[j], np.stack([ex, ey], -1))
        dist = np.linalg.norm(xy[:, :, None] - xy[:, None, :], axis=-1)
        np.testing.assert_array_equal(dist, dist[:1].repeat(8, 0))  # the same distances
    assert set(np.asarray(k2)) <= set(range(3, 7)) and set(np.asarray(k1)) == {M - 1}
    # the same day: a rule that reads distances only plays every image alike
    env = stage.env
    rule = make_nearest_feasible(config.env)

    @jax.jit
    def play(instances, k1, k2):
        states, timesteps = jax.vmap(env.init)(instances, k1, k2)
        return rollout(env, rule, jax.random.key(0), states, timesteps)

    final, _, traj = play(instances, k1, k2)
    for i in range(2):
        rows = slice(8 * i, 8 * i + 8)
        assert len(set(np.asarray(final.total_reward[rows]))) == 1
        np.testing.assert_array_equal(traj.action[rows], traj.action[8 * i][None].repeat(8, 0))
    # one iteration trains on the K copies: finite, and the parameters move
    state = jax.jit(stage.init)(jax.random.key(2))
    before = jax.tree.map(np.asarray, state.params)
    new, metrics = jax.jit(stage.update)(state)
    assert all(np.isfinite(float(v)) for v in metrics.values())
    moved = jax.tree.map(lambda a, b: np.any(a != np.asarray(b)), before, new.params)
    assert any(jax.tree.leaves(moved))


def test_logged_totals_first_beta1_step_and_the_divergence_choice(macopo_run):
    out, config = macopo_run
    rows = read_metrics(out)
    for r in rows:  # the logged total is pg + beta2 * value + beta1 * cross-entropy
        total = r["pg_loss"] + config.beta2 * r["value_loss"] + r["beta1"] * r["cross_entropy"]
        assert r["loss"] == pytest.approx(total, rel=1e-4, abs=1e-5)
    # Adam's first step of log beta1 is exactly its step size (sign of the gradient:
    # up, the divergence starts above its target)
    assert rows[0]["beta1"] == pytest.approx(config.beta1_init)
    step = np.log(rows[1]["beta1"]) - np.log(rows[0]["beta1"])
    assert step == pytest.approx(config.beta1_learning_rate, rel=1e-3)
    # divergence="cross_entropy" holds beta1 against H(mu~||pi), "kl" against KL
    for divergence, d, direction in [("kl", 0.5, -1), ("cross_entropy", 2.0, +1)]:
        cfg = TrainConfig(**{**config.__dict__, "divergence": divergence, "target_divergence": 1.0})
        stage = Stage.create(cfg, PolicyModel.create(cfg.model, cfg.stage_env))
        state = stage.init(jax.random.key(0))
        grads = jax.tree.map(jnp.zeros_like, state.params)
        metrics = {"kl": jnp.asarray(0.5), "cross_entropy": jnp.asarray(2.0)}
        new, m = stage.apply_gradients(state, grads, metrics, jax.random.key(1))
        assert float(m["divergence"]) == d
        moved = float(new.log_beta1 - state.log_beta1)
        assert moved == pytest.approx(direction * cfg.beta1_learning_rate, rel=1e-3)


def test_gradient_clipping_and_init_from_expert(expert_run):
    expert_dir, config, _, final = expert_run
    assert config.max_grad_norm == 1.0  # the cpu preset clips
    stage = Stage.create(config)
    state = stage.init(jax.random.key(0))
    grads = jax.tree.map(lambda x: jnp.full_like(x, 100.0), state.params)
    new, m = stage.apply_gradients(state, grads, {}, jax.random.key(1))
    # Adam's first moment holds (1 - b1) x the clipped gradient: norm 0.1 x max_grad_norm
    adam = new.opt_state[1][0]
    norm = np.sqrt(sum(float(jnp.sum(x * x)) for x in jax.tree.leaves(adam.mu)))
    assert norm == pytest.approx(0.1 * config.max_grad_norm, rel=1e-4)
    assert float(m["grad_norm"]) > 100  # the logged norm is the raw gradient's
    # init_from_expert: stage 2 starts from the expert's final parameters
    mapg = TrainConfig(**{**config.__dict__, "stage": "mapg", "init_from_expert": True,
                          "k2_range": (3, 4)})  # fmt: skip
    start = make_train(mapg, expert_dir).init_state()
    chex.assert_trees_all_equal(start.params, final.params)
    # init_from: any stage starts from a run's latest parameters (fine-tuning); its
    # model must hold the same parameters (the depot guard may differ)
    tuned = dataclasses.replace(config, init_from=str(expert_dir), iterations=7)
    trainer = make_train(tuned)
    chex.assert_trees_all_equal(trainer.init_state().params, final.params)
    assert trainer.init_iteration == ckpt.latest_iteration(expert_dir)
    unguarded = dataclasses.replace(tuned.model, depot_guard=False)
    make_train(dataclasses.replace(tuned, model=unguarded))
    wider = dataclasses.replace(tuned.model, embed_dim=2 * tuned.model.embed_dim)
    with pytest.raises(ValueError, match=r"init_from .*differs from this run's"):
        make_train(dataclasses.replace(tuned, model=wider))
    with pytest.raises(ValueError, match=r"TrainConfig\.init_from must be None when"):
        dataclasses.replace(mapg, init_from=str(expert_dir))
    fresh = make_train(TrainConfig(**{**mapg.__dict__, "init_from_expert": False})).init_state()
    assert not all(
        np.array_equal(a, b)
        for a, b in zip(jax.tree.leaves(fresh.params), jax.tree.leaves(final.params), strict=True)
    )


def test_the_pure_train_function_vmapped_over_seeds_equals_the_runs_one_by_one(cache_dir, tmp_path):
    # two seeds in one program (make_train_fn, vmapped) against the two chunked runs
    # that Trainer.run plays from config.seed, one after the other: the same iteration
    # body, so the same episodes, metrics and parameters (up to XLA's float rounding)
    base = dataclasses.replace(
        _config(EXPERT_ARGS, tmp_path / "x"), batch_size=8, iterations=3, chunk_iterations=3
    )  # one chunk: one compiled program per side (the second run's from the cache)
    train = make_train_fn(base)
    states, metrics = jax.jit(jax.vmap(train))(jax.vmap(jax.random.key)(jnp.arange(2)))
    assert metrics["reward"].shape == (2, 3)
    chex.assert_trees_all_equal(states.iteration, jnp.array([3, 3], jnp.int32))
    for seed in (0, 1):
        out = tmp_path / f"seed{seed}"
        final = make_train(dataclasses.replace(base, seed=seed)).run(out, progress=False)
        one = jax.tree.map(lambda x, s=seed: x[s], states)
        chex.assert_trees_all_close(one.params, final.params, rtol=1e-4, atol=1e-5)
        np.testing.assert_array_equal(one.key, final.key)
        rows = read_metrics(out)
        for name in ("reward", "served", "decisions", "loss"):
            np.testing.assert_allclose(
                metrics[name][seed], [r[name] for r in rows], rtol=1e-4, atol=1e-5
            )
    assert not np.allclose(metrics["reward"][0], metrics["reward"][1])  # two seeds
    with pytest.raises(ValueError, match="num_devices must be 1"):
        make_train_fn(dataclasses.replace(base, num_devices=2, batch_size=8))


# ---------------------------------------------------------------- resume


def _cli(args, cache_dir, **kw):
    # This process's device count (conftest), so that the subprocess compiles for the same
    # topology and finds the programs this process compiled in the cache (the count
    # is not part of the cache key; the topology is).
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        flags = f"{flags} --xla_force_host_platform_device_count={jax.device_count()}".strip()
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache_dir), "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": flags}  # fmt: skip
    cmd = [sys.executable, "-m", "jaxvrp.cli", *args]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, **kw)


def _kill_after_a_checkpoint(args, out, cache_dir, total):
    """Starts `jaxvrp train ARGS`, SIGKILLs it once a checkpoint exists, plants the
    debris of a kill (a save cut off half-way, half a metric line past the checkpoint)
    and returns (the checkpoint it was killed at, the metric file's bytes up to it)."""
    proc = _cli(args, cache_dir)
    deadline = time.time() + 240
    while ckpt.latest_iteration(out) is None and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = ckpt.latest_iteration(out)
    assert killed_at is not None and killed_at < total
    # A save cut off half-way leaves a temporary directory: it must be ignored.
    tmp = out / ckpt.CHECKPOINTS / f"{killed_at + 10}.orbax-checkpoint-tmp-1"
    tmp.mkdir()
    (tmp / "junk").write_text("partial")
    assert ckpt.latest_iteration(out) == killed_at
    # The rows up to the checkpoint, as the killed process wrote them.
    lines = (out / ckpt.METRICS_FILE).read_bytes().splitlines(keepends=True)
    prefix = b"".join(lines[:killed_at])
    assert [json.loads(x)["iteration"] for x in lines[:killed_at]] == list(range(1, killed_at + 1))
    # Metric rows past the checkpoint (and half a line) are dropped and recomputed.
    with open(out / ckpt.METRICS_FILE, "a") as f:
        f.write(json.dumps({"iteration": killed_at + 1, "reward": -99.0}) + '\n{"iterat')
    return killed_at, prefix


def _resume(args, out, cache_dir, killed_at, prefix, total):
    """Resumes the killed run in a new process; checks that it started from the
    checkpoint: its own word, and the rows up to it byte-identical and untouched."""
    resumed = _cli([*args, "--resume"], cache_dir)
    log = resumed.communicate(timeout=240)[0].decode()
    assert resumed.returncode == 0, log
    assert f"resuming at iteration {killed_at} (iterations {killed_at + 1}-{total}" in log, log
    assert (out / ckpt.METRICS_FILE).read_bytes().startswith(prefix)
    assert [r["iteration"] for r in read_metrics(out)] == list(range(1, total + 1))


def test_a_macopo_run_killed_mid_run_resumes_to_a_bit_identical_state(
    expert_run, macopo_run, cache_dir, tmp_path
):
    """Every leaf of the final state (parameters, both optimiser states, log beta1, the
    PRNG key, the iteration) equals the uninterrupted run's."""
    ref_dir, config = macopo_run
    out = tmp_path / "killed-macopo"
    args = [*EXPERT_ARGS, "--stage", "macopo", "--expert", str(expert_run[0]), "--k2-range",
            "3", "4", "--iterations", "30", "--seed", "4", "--target-divergence", "0.1",
            "--out", str(out), "--no-progress"]  # fmt: skip
    killed_at, prefix = _kill_after_a_checkpoint(args, out, cache_dir, config.iterations)
    _resume(args, out, cache_dir, killed_at, prefix, config.iterations)
    target = jax.eval_shape(make_train(config, expert_run[0]).init_state)
    chex.assert_trees_all_equal(
        ckpt.restore_checkpoint(out, target), ckpt.restore_checkpoint(ref_dir, target)
    )
    assert _rows(out) == _rows(ref_dir)


def test_a_two_device_run_killed_mid_run_resumes_on_one_device(expert_run, cache_dir, tmp_path):
    """The resumed one-device process continues from the two-device checkpoint exactly
    as an in-process one-device continuation of the same checkpoint does (every leaf);
    the two-device part equals one device's only up to rounding, by design."""
    _, config, _, _ = expert_run
    out = tmp_path / "killed-2dev"
    args = [*EXPERT_ARGS, "--out", str(out), "--no-progress"]
    killed_at, prefix = _kill_after_a_checkpoint(
        [*args, "--num-devices", "2"], out, cache_dir, config.iterations
    )
    copy = tmp_path / "continued-in-process"
    shutil.copytree(out, copy)
    # in-process first: the resumed process then finds its program in the cache
    expected = make_train(config).run(copy, resume=True, progress=False)
    _resume([*args, "--num-devices", "1"], out, cache_dir, killed_at, prefix, config.iterations)
    target = jax.eval_shape(make_train(config).init_state)
    chex.assert_trees_all_equal(ckpt.restore_checkpoint(out, target), expected)
    assert json.loads((out / ckpt.CONFIG_FILE).read_text())["num_devices"] == 1


# ---------------------------------------------------------------- errors


def test_bad_config_values_stop_with_the_field_named():
    env = EnvConfig(num_customers=N, num_vehicles=M)
    for kwargs, field in [
        ({"learning_rate": -1e-4}, "learning_rate"),
        ({"learning_rate": float("nan")}, "learning_rate"),
        ({"batch_size": 0}, "batch_size"),
        ({"stage": "ppo"}, "stage"),
        ({"k1_range": (0, M)}, "k1_range"),
        ({"k2_range": (0, 3)}, "k2_range"),
        ({"k2_range": (5, 3)}, "k2_range"),
        ({"k2_range": (1, N + 1)}, "k2_range"),
        ({"discount": 0.0}, "discount"),
        ({"beta1_init": 0.0}, "beta1_init"),
        ({"divergence": "tv"}, "divergence"),
        ({"max_grad_norm": -1.0}, "max_grad_norm"),
        ({"lr_schedule": "step"}, "lr_schedule"),
        ({"num_devices": 0}, "num_devices"),
        ({"batch_size": 6, "num_devices": 4}, "num_devices"),
        ({"baseline": "greedy"}, "baseline"),
        ({"augment": 1}, "augment"),
        ({"rollouts_per_instance": 0}, "rollouts_per_instance"),
        ({"baseline": "shared"}, "rollouts_per_instance"),
    ]:
        with pytest.raises(ValueError, match=rf"TrainConfig\.{field}"):
            TrainConfig(env=env, **kwargs)
    # K must divide each device's share of the batch: the message names both
    with pytest.raises(
        ValueError, match=r"rollouts_per_instance .*device_batch_size .* 8 / 2 = 4\)"
    ):
        TrainConfig(env=env, batch_size=8, num_devices=2, rollouts_per_instance=8)
    assert (
        TrainConfig(env=env, batch_size=8, num_devices=2, rollouts_per_instance=4).num_instances
        == 2
    )
    with pytest.raises(ValueError, match=r"TrainConfig\.k2_range must be None for stage 'expert'"):
        TrainConfig(env=env, stage="expert", k2_range=(3, 4))
    with pytest.raises(ValueError, match=r"TrainConfig\.init_from_expert"):
        TrainConfig(env=env, stage="expert", init_from_expert=True)
    with pytest.raises(ValueError, match=r"missing (Env|Train)Config fields"):
        TrainConfig.from_dict({"stage": "mapg"})
    with pytest.raises(ValueError, match="preset"):
        TrainConfig.preset("gpu")
    too_many = jax.local_device_count() + 1
    with pytest.raises(ValueError, match=r"num_devices must be <= the .*xla_force_host_platform"):
        make_train(TrainConfig(env=env, batch_size=too_many, num_devices=too_many))


def test_a_stored_config_from_before_a_field_was_added_loads_as_it_ran():
    stored = TrainConfig(lr_schedule="constant").to_dict()
    assert stored["model"]["depot_guard"] is True  # every run records its guard
    del stored["lr_schedule"]  # written before the field existed
    del stored["baseline"], stored["rollouts_per_instance"], stored["augment"]
    assert TrainConfig.from_dict(stored) == TrainConfig(lr_schedule="constant")
    # The depot guard is a mask on the outputs: a run from before it loads with it on
    # (the default of evaluation), unless its config.json says false.
    del stored["model"]["depot_guard"], stored["init_from"], stored["env"]["fleet_ratio_range"]
    assert TrainConfig.from_dict(stored).model.depot_guard is True
    stored["model"]["depot_guard"] = False
    assert TrainConfig.from_dict(stored).model.depot_guard is False
    stored["lr_shedule"] = "cosine"  # a misspelt field is still refused
    with pytest.raises(ValueError, match=r"unknown TrainConfig fields \['lr_shedule'\]"):
        TrainConfig.from_dict(stored)


@pytest.mark.parametrize("schedule", ["constant", "linear", "cosine"])
def test_learning_rate_schedules_start_at_the_rate_and_decay_to_zero(schedule):
    config = TrainConfig(learning_rate=1e-2, iterations=10, lr_schedule=schedule)
    opt = Stage.create(config).optimizer()
    params = {"w": jnp.zeros(())}
    state = opt.init(params)
    steps = []
    for _ in range(config.iterations + 1):  # Adam's first step is -lr * sign(g)
        update, state = opt.update({"w": jnp.ones(())}, state, params)
        steps.append(-float(update["w"]))
    assert steps[0] == pytest.approx(1e-2, rel=1e-3)
    if schedule == "constant":
        assert steps[-1] == pytest.approx(1e-2, rel=1e-3)
    else:  # falls monotonically to exactly 0 at `iterations`
        assert np.all(np.diff(steps) < 0)
        assert steps[-1] == 0.0
        assert steps[5] < (0.6e-2 if schedule == "linear" else 0.55e-2)


def test_stage2_needs_a_compatible_expert(expert_run, tmp_path):
    expert_dir, config, _, _ = expert_run
    macopo = TrainConfig(**{**config.__dict__, "stage": "macopo", "k2_range": (3, 4)})
    with pytest.raises(ValueError, match="needs the expert"):
        make_train(macopo)
    with pytest.raises(ValueError, match="not a directory"):
        make_train(macopo, tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"no config\.json"):
        make_train(macopo, tmp_path / "empty")
    for env_change, field in [
        ({"num_customers": N + 1}, "num_customers"),
        ({"num_vehicles": 2}, "num_vehicles"),
    ]:
        env = EnvConfig(**{**config.env.__dict__, **env_change})
        other = TrainConfig(**{**macopo.__dict__, "env": env, "k2_range": (3, 4), "k1_range": None})
        with pytest.raises(ValueError, match=field):
            make_train(other, expert_dir)
    wider = TrainConfig(
        **{**macopo.__dict__, "model": ModelConfig.small(variant="fast", embed_dim=64)}
    )
    with pytest.raises(ValueError, match="embed_dim"):
        make_train(wider, expert_dir)
    # A stage-2 run is no expert; a run without a checkpoint has nothing to load.
    partial = tmp_path / "partial"
    partial.mkdir()
    (partial / "config.json").write_text(config.to_json())
    with pytest.raises(ValueError, match="no complete checkpoint"):
        make_train(macopo, partial)
    (partial / "config.json").write_text(macopo.to_json())
    with pytest.raises(ValueError, match="not an expert"):
        make_train(macopo, partial)
    with pytest.raises(ValueError, match="only used by stage"):
        make_train(config, expert_dir)


def test_run_directory_of_another_run_and_corrupt_checkpoints_are_refused(expert_run, tmp_path):
    expert_dir, config, _, _ = expert_run
    other = TrainConfig(**{**config.__dict__, "learning_rate": 3e-4, "seed": 5})
    with pytest.raises(ValueError, match="already holds a run"):
        make_train(config).run(expert_dir, progress=False)
    with pytest.raises(ValueError, match="learning_rate, seed"):
        make_train(other).run(expert_dir, resume=True, progress=False)
    shorter = TrainConfig(**{**config.__dict__, "iterations": 20})
    with pytest.raises(ValueError, match="past the 20 iterations"):
        make_train(shorter).run(expert_dir, resume=True, progress=False)
    bad = tmp_path / "bad"
    shutil.copytree(expert_dir, bad)
    (bad / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="unreadable config"):
        load_policy(bad)
    (bad / "config.json").write_text(json.dumps({**config.to_dict(), "lr": 1}))
    with pytest.raises(ValueError, match="unknown TrainConfig fields"):
        load_policy(bad)
    (bad / "config.json").write_text(config.to_json())
    step = ckpt.latest_iteration(bad)
    for f in (bad / ckpt.CHECKPOINTS / str(step)).rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "METADATA" not in f.name.upper():
            f.write_bytes(b"\x00garbage" * 4)
    with pytest.raises(ValueError, match="corrupt"):
        load_policy(bad)
    with pytest.raises(ValueError, match="no such run directory"):
        load_policy(tmp_path / "nowhere")


def _rows(run_dir):
    """The metric rows without their wall-clock rate."""
    rows = read_metrics(run_dir)
    return [{k: v for k, v in r.items() if k != "chunk_instances_per_s"} for r in rows]


def _damage(run_dir, iteration, how):
    """Truncates or deletes the largest array file of checkpoint `iteration`."""
    files = [f for f in (run_dir / ckpt.CHECKPOINTS / str(iteration)).rglob("*")
             if f.is_file() and f.parent.name == "d"]  # fmt: skip
    target = max(files, key=lambda f: f.stat().st_size)
    if how == "truncate":
        target.write_bytes(target.read_bytes()[: target.stat().st_size // 2])
    else:
        target.unlink()


def test_a_damaged_latest_checkpoint_resumes_from_the_newest_good_one(expert_run, tmp_path, capfd):
    ref_dir, config, _, final = expert_run
    run = tmp_path / "damaged"
    shutil.copytree(ref_dir, run)
    assert ckpt.complete_iterations(run) == [40, 30]
    _damage(run, 40, "truncate")
    with pytest.raises(ValueError, match=r"checkpoint 40 .* is corrupt"):
        load_policy(run)  # evaluation never falls back to an older checkpoint
    state = make_train(config).run(run, resume=True, progress=False)
    err = capfd.readouterr().err
    assert "checkpoint(s) 40 could not be read" in err and "resuming from checkpoint 30" in err
    assert (run / ckpt.DAMAGED / "40").is_dir()  # set aside, not deleted
    # iterations 31-40 ran again, to the same parameters and metric rows
    chex.assert_trees_all_equal(state.params, final.params)
    assert _rows(run) == _rows(ref_dir)
    assert ckpt.complete_iterations(run) == [40, 30]
    # Every checkpoint damaged: the resume stops and names each; nothing is moved.
    _damage(run, 40, "delete")
    _damage(run, 30, "truncate")
    with pytest.raises(ValueError, match=r"no checkpoint can be restored: .*40.*30"):
        make_train(config).run(run, resume=True, progress=False)
    assert ckpt.complete_iterations(run) == [40, 30]
    # Shapes that disagree with config.json (the model's width edited by hand).
    other = tmp_path / "reshaped"
    shutil.copytree(ref_dir, other)
    wide_model = ModelConfig.small(variant="fast", embed_dim=64)
    wide = TrainConfig(**{**config.__dict__, "model": wide_model})
    (other / ckpt.CONFIG_FILE).write_text(wide.to_json())
    with pytest.raises(ValueError, match=r"incompatible with config\.json"):
        load_policy(other)
    with pytest.raises(ValueError, match="no checkpoint can be restored"):
        make_train(wide).run(other, resume=True, progress=False)


def test_a_stage2_resume_without_its_run_json_or_beside_another_process_stops(
    expert_run, macopo_run, tmp_path
):
    expert_dir = expert_run[0]
    out, config = macopo_run
    run = tmp_path / "macopo"
    shutil.copytree(out, run)
    before = (run / ckpt.METRICS_FILE).read_bytes()
    # Another process holding the run's lock (as a training process does, `RunLock`).
    hold = (
        "import fcntl, sys, time; f = open(sys.argv[1], 'a+'); fcntl.flock(f, fcntl.LOCK_EX); "
        "f.truncate(0); f.write('pid 1 on elsewhere'); f.flush(); print('held', flush=True); "
        "time.sleep(120)"
    )
    holder = subprocess.Popen(
        [sys.executable, "-c", hold, str(run / ckpt.LOCK_FILE)], stdout=subprocess.PIPE
    )
    try:
        assert holder.stdout.readline().strip() == b"held"
        with pytest.raises(ValueError, match=r"another process is training .*pid 1 on elsewhere"):
            make_train(config, expert_dir).run(run, resume=True, progress=False)
    finally:
        holder.kill()
        holder.wait()
    (run / ckpt.RUN_FILE).write_text("{half")
    with pytest.raises(ValueError, match=r"run\.json: missing or unreadable"):
        make_train(config, expert_dir).run(run, resume=True, progress=False)
    (run / ckpt.RUN_FILE).unlink()
    with pytest.raises(ValueError, match=r"run\.json: missing or unreadable"):
        make_train(config, expert_dir).run(run, resume=True, progress=False)
    assert (run / ckpt.METRICS_FILE).read_bytes() == before


def test_a_chunk_that_is_not_finite_stops_the_run_and_keeps_the_last_good_checkpoint(
    expert_run, tmp_path, monkeypatch
):
    from jaxvrp.train.run import _check_finite

    ref_dir, config, _, final = expert_run
    run = tmp_path / "poisoned"
    shutil.copytree(ref_dir, run)
    longer = TrainConfig(**{**config.__dict__, "iterations": 50})
    trainer = make_train(longer)
    real = trainer.chunk_fn()

    class Poisoned:  # the compiled chunk, then its parameters blown up (the chunk's own
        # program, the one the resume below compiles: loaded from XLA's cache there)
        def lower(self, state, expert, length):
            program = real.lower(state, expert, length)
            return type("Lowered", (), {"compile": lambda _: poisoned(program.compile())})()

    def poisoned(chunk):
        def run(state, expert):
            state, metrics = chunk(state, expert)
            params = jax.tree.map(lambda x: x * jnp.inf, state.params)
            return state.replace(params=params), metrics

        return run

    trainer.chunk_fn = Poisoned
    with pytest.raises(FloatingPointError, match="iteration 50: the parameters are not finite"):
        trainer.run(run, resume=True, progress=False)
    assert ckpt.latest_iteration(run) == 40
    assert read_metrics(run) == read_metrics(ref_dir)  # nothing of the chunk written
    # A metric that is not finite is named with its iteration.
    metrics = {"loss": np.array([1.0, 2.0, np.nan]), "grad_norm": np.ones(3)}
    with pytest.raises(FloatingPointError, match=r"iteration 13: loss is nan .*iteration 40"):
        _check_finite(run, metrics, final, 10)
    metrics = {"loss": np.ones(2), "grad_norm": np.array([1.0, np.inf])}
    with pytest.raises(FloatingPointError, match="iteration 12: grad_norm is inf"):
        _check_finite(run, metrics, final, 10)
    _check_finite(run, {"loss": np.ones(2), "grad_norm": np.ones(2)}, final, 10)  # finite
    # The run resumes from its last good checkpoint. Re-tracing guard: its two chunks of
    # 10 iterations trace the training chunk once.
    chex.clear_trace_counter()
    monkeypatch.setattr(Stage, "run_chunk", chex.assert_max_traces(Stage.run_chunk, n=1))
    further = TrainConfig(**{**config.__dict__, "iterations": 60})
    state = make_train(further).run(run, resume=True, progress=False)
    assert int(state.iteration) == 60 and ckpt.latest_iteration(run) == 60


# ---------------------------------------------------------------- outputs


def test_load_policy_gives_the_contract_for_every_stage(expert_run, macopo_run):
    for run_dir, k2 in [(expert_run[0], N), (macopo_run[0], 4)]:
        env_config, params, apply = load_policy(run_dir)
        assert isinstance(env_config, EnvConfig) and env_config.K2 == k2
        env = VRPTW(env_config)

        @jax.jit
        def first_decision(params, key, env=env, apply=apply, k2=k2):  # one program
            return apply(params, env.reset(key, M - 1, k2)[1].observation)

        logits, value = first_decision(params, jax.random.key(0))
        chex.assert_shape(logits, (1 + k2,))
        chex.assert_shape(value, ())
        chex.assert_tree_all_finite(value)
    # the expert's final parameters are what it loads
    chex.assert_trees_all_equal(load_policy(expert_run[0])[1], expert_run[3].params)
    files = {p.name for p in expert_run[0].iterdir()}
    assert {"config.json", "run.json", "metrics.jsonl", "checkpoints"} <= files
    info = json.loads((expert_run[0] / "run.json").read_text())
    assert info["versions"]["jax"] == jax.__version__
    root = Path(__file__).resolve().parents[1]
    head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                          text=True, check=False).stdout.strip()  # fmt: skip
    assert info["git_revision"] == (head or None)  # the revision the run was trained at


def test_plots_are_written_from_run_directories(expert_run, macopo_run, tmp_path, monkeypatch):
    import matplotlib.axes

    drawn = []  # (label, x, y) of every labelled line the figures draw
    original = matplotlib.axes.Axes.plot

    def record(self, *args, **kw):
        if len(args) >= 2 and kw.get("label"):
            drawn.append((kw["label"], np.asarray(args[0]), np.asarray(args[1])))
        return original(self, *args, **kw)

    monkeypatch.setattr(matplotlib.axes.Axes, "plot", record)
    paths = plot_runs([expert_run[0], macopo_run[0]], tmp_path)
    assert {p.name for p in paths} == {"reward.png", "beta1.png", "divergence.png"}

    def curves(run_dir, prefix=""):
        return [(x, y) for label, x, y in drawn
                if label.startswith(prefix) and label.endswith(f"({run_dir.name})")]  # fmt: skip

    # the curves are the runs' metrics (40 and 30 rows: no smoothing below 100)
    for run_dir in (expert_run[0], macopo_run[0]):
        rows = read_metrics(run_dir)
        x, y = curves(run_dir)[0]  # the reward figure comes first
        np.testing.assert_array_equal(x, [r["instances"] for r in rows])
        np.testing.assert_array_equal(y, [r["reward"] for r in rows])
    rows = read_metrics(macopo_run[0])
    beta1 = curves(macopo_run[0])[1]  # then beta1, then the divergence
    np.testing.assert_array_equal(beta1[1], [r["beta1"] for r in rows])
    (kl,) = curves(macopo_run[0], "KL")
    np.testing.assert_array_equal(kl[1], [r["kl"] for r in rows])
    assert main(["plot", str(macopo_run[0]), "--out", str(tmp_path / "cli")]) == 0
    assert (tmp_path / "cli" / "beta1.png").exists()


def test_stage2_batches_sample_k_per_instance_in_the_configured_ranges():
    config = TrainConfig.preset(
        "cpu",
        "mapg",
        env=EnvConfig(num_customers=N, num_vehicles=M),
        batch_size=4000,
        k1_range=(0, 2),
        k2_range=(2, 5),
    )
    stage = Stage.create(config)
    k1, k2 = jax.jit(stage.sample_ks)(jax.random.key(0))
    assert set(np.unique(k1)) == {0, 1, 2} and set(np.unique(k2)) == {2, 3, 4, 5}
    assert stage.env.config.K1 == 2 and stage.env.config.K2 == 5  # buffers: largest k
    policy1 = TrainConfig.preset("paper", "macopo", k1_range=(1, 9), k2_range=(50, 50))
    assert policy1.ks == ((1, 9), (50, 50))
    assert TrainConfig.preset("paper", "macopo").ks == ((9, 9), (10, 50))  # policy 2
    assert TrainConfig.preset("paper", "expert").ks == ((9, 9), (50, 50))


def test_shipped_policy_loads_by_name():
    from jaxvrp.train.checkpoint import shipped_policies

    assert "cpu-expert" in shipped_policies()
    env_config, params, apply = load_policy("cpu-expert")
    assert env_config.num_customers == 50 and env_config.K2 == 50
    env = VRPTW(env_config)
    first_decision = jax.jit(lambda p, key: apply(p, env.reset(key, 9, 50)[1].observation))
    logits, value = first_decision(params, jax.random.key(0))
    chex.assert_shape(logits, (51,))
    chex.assert_tree_all_finite(value)
    with pytest.raises(ValueError, match="shipped: cpu-expert"):
        load_policy("no-such-policy")


def test_resumed_stage2_must_see_the_same_expert_checkpoint(expert_run, macopo_run, tmp_path):
    expert_dir = expert_run[0]
    out, config = macopo_run
    info = json.loads((out / "run.json").read_text())
    assert info["expert_dir"] == str(expert_dir.resolve())
    assert info["expert_iteration"] == expert_run[1].iterations
    copy = tmp_path / "expert-copy"
    shutil.copytree(expert_dir, copy)
    with pytest.raises(ValueError, match="trained against expert"):
        make_train(config, copy).run(out, resume=True, progress=False)
    # the same expert: a finished run resumes to nothing left to do, and does nothing
    metrics_before = (out / ckpt.METRICS_FILE).read_bytes()
    checkpoints_before = ckpt.complete_iterations(out)
    trainer = make_train(config, expert_dir)

    class NeverRun:  # a chunk that fails the test if it is ever compiled
        def lower(self, *args):
            raise AssertionError("a finished run compiled a training chunk on resume")

    trainer.chunk_fn = NeverRun
    state = trainer.run(out, resume=True, progress=False)
    assert int(state.iteration) == config.iterations
    assert (out / ckpt.METRICS_FILE).read_bytes() == metrics_before
    assert ckpt.complete_iterations(out) == checkpoints_before
