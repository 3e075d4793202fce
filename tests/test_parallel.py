"""Data parallelism (`jaxvrp.parallel`): training and the k-sweep split over the two host
CPU devices the suite's configuration gives (conftest), against the one-device
programs; buffer donation; mixed precision; and a two-process `jax.distributed` run
(whose checkpoint, saved over two devices, is restored on one).

Sizes are the smallest that still split a batch: N = 6, M = 3, a one-layer width-8
model, batches of 8 episodes.
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import subprocess
import sys

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvrp import VRPTW, EnvConfig, ModelConfig, PolicyModel, load_policy, parallel
from jaxvrp.eval import LoadedPolicy, fixed_instances, k_grid, sweep_instances
from jaxvrp.train import TrainConfig, make_train, read_metrics
from jaxvrp.train import checkpoint as ckpt
from jaxvrp.train.stages import Stage

# One xdist worker runs this module (pyproject: --dist loadgroup): its module fixtures and
# cached programs are built once, not once per worker.
pytestmark = pytest.mark.xdist_group("parallel")

ENV = EnvConfig(num_customers=6, num_vehicles=3)
MODEL = ModelConfig(variant="fast", num_layers=1, embed_dim=8, ff_dim=8, num_heads=2)
BASE = dict(env=ENV, model=MODEL, batch_size=8, target_divergence=0.1, k2_range=(2, 4))


def max_diff(a, b) -> float:
    pairs = zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    return max(float(jnp.max(jnp.abs(x - y))) for x, y in pairs)


@pytest.fixture(scope="module")
def stages():
    """MACOPO on one device and on two, the same config otherwise, with a fresh expert."""
    if jax.device_count() < 2:
        pytest.skip("needs the two host devices of the suite's configuration (conftest)")
    expert_cfg = TrainConfig.preset("cpu", "expert", env=ENV, model=MODEL)
    expert = PolicyModel.create(MODEL, expert_cfg.stage_env)
    expert_params = jax.jit(expert.init)(jax.random.key(7))
    one = Stage.create(TrainConfig.preset("cpu", "macopo", **BASE), expert)
    two = Stage.create(TrainConfig.preset("cpu", "macopo", num_devices=2, **BASE), expert)
    return one, two, expert_params


def test_a_sharded_update_equals_the_unsharded_one_at_the_same_global_batch(stages):
    """The same episodes, the same gradient (its norm: a second mean over the devices
    would halve it, which Adam's first step would hide), the same update; the episodes
    really are split, and the chunk donates its state."""
    one, two, expert_params = stages
    # The trainer's chunk donates its state: parameters and optimiser states are updated
    # in place (the lowered module aliases them to the outputs; the inputs are gone).
    # (Each its own state: replicating may share the first device's buffers.)
    inputs = [(jax.jit(stage.init)(jax.random.key(0)), expert_params) for stage in (one, two)]
    inputs[1] = two.replicate(inputs[1])
    outputs, programs = [], []
    for stage, (old, expert) in zip((one, two), inputs, strict=True):
        lowered = stage.jit_chunk(donate=True).lower(old, expert, 1)
        assert "tf.aliasing_output" in lowered.as_text()
        programs.append(lowered.compile())
        outputs.append(programs[-1](old, expert))
        assert all(x.is_deleted() for x in jax.tree.leaves((old.params, old.opt_state)))
    (new1, mm1), (new2, mm2) = outputs
    # Each device computes its own episodes: nothing of the batch is gathered (a global
    # sort of the episodes once made every device do the whole batch's work).
    text = programs[1].as_text()
    assert "all-reduce" in text and "all-gather" not in text and "all-to-all" not in text
    assert float(mm1["grad_norm"][0]) > 0.1
    for name in ("grad_norm", "reward", "served", "late", "decisions", "kl", "loss"):
        assert float(mm2[name][0]) == pytest.approx(float(mm1[name][0]), rel=1e-5), name
    assert float(mm2["max_decisions"][0]) == float(mm1["max_decisions"][0])
    assert max_diff(new1.params, new2.params) < 1e-6
    assert float(new2.log_beta1) == pytest.approx(float(new1.log_beta1), rel=1e-5)
    chex.assert_trees_all_equal(new2.key, new1.key)
    # Parameters come back whole on both devices; each device plays half the episodes:
    # its program holds 4 instances' travel speeds [4, M, N+1], never the batch's 8.
    leaf = jax.tree.leaves(new2.params)[0]
    assert leaf.sharding.is_fully_replicated and len(leaf.addressable_shards) == 2
    assert "f32[4,3,7]" in text and "f32[8,3,7]" not in text
    assert "f32[8,3,7]" in programs[0].as_text()


def test_a_batch_that_does_not_split_stops_with_a_clear_message():
    with pytest.raises(ValueError, match=r"TrainConfig\.num_devices .* divides batch_size = 6"):
        TrainConfig(env=ENV, batch_size=6, num_devices=4)
    with pytest.raises(ValueError, match=r"num_devices must be <= the \d+ local device"):
        parallel.make_mesh(jax.device_count() + 1)
    with pytest.raises(ValueError, match="--coordinator HOST:PORT"):
        parallel.initialize("localhost:1234", None, None)
    with pytest.raises(ValueError, match=r"process_id must be an int in 0\.\.1"):
        parallel.initialize("localhost:1234", 2, 2)


def test_a_sharded_sweep_equals_the_unsharded_one_exactly(stages):
    """Five instances over two devices (padded to six): the result of the policy (best
    of two sampled episodes, so the keys matter) and of the expert on every instance
    and view is the one-device result, bit for bit (each instance's key is its own):
    every reward and count of every row. The divergence from the expert (tv) is a mean
    of softmax differences, whose last bits XLA's vectorised exp may round differently
    at another per-device batch shape (seen on one host): it agrees to 1e-6."""
    one, _, expert_params = stages
    cfg = ENV
    instances = fixed_instances(cfg, 5, seed=11)
    env = VRPTW(cfg)
    model = PolicyModel.create(MODEL, env.config)
    policy = LoadedPolicy("po", model, jax.jit(model.init)(jax.random.key(1)), "macopo")
    expert = LoadedPolicy("FO expert", model, expert_params, "expert")
    views = k_grid(cfg, [2, 6])
    kw = dict(views=views, seed=5, progress=False, samples=2, baselines=False)
    single = sweep_instances("s", cfg, instances, [policy], expert, **kw)
    split = sweep_instances("s", cfg, instances, [policy], expert, num_devices=2, **kw)
    assert single.rewards.keys() == split.rewards.keys()
    for k in single.rewards:
        np.testing.assert_array_equal(split.rewards[k], single.rewards[k], err_msg=str(k))
        assert split.rewards[k].shape == (5,)
    tv = ("tv_mean", "tv_max")
    exact = lambda rows: [{k: v for k, v in r.items() if k not in tv} for r in rows]  # noqa: E731
    assert exact(split.rows) == exact(single.rows)
    with_tv = [(a, b) for a, b in zip(split.rows, single.rows, strict=True) if "tv_mean" in b]
    assert with_tv
    for a, b in with_tv:
        assert [a[k] for k in tv] == pytest.approx([b[k] for k in tv], rel=1e-6, abs=1e-7)
    assert {t["num_devices"] for t in split.timings} == {2}


def test_bfloat16_products_keep_float32_parameters_and_close_logits():
    """matmul_dtype="bfloat16": the same parameters (float32) load under either
    setting; logits stay float32, masked slots at finfo.min, within bf16 rounding of
    the float32 ones; gradients are float32 and finite."""
    env = VRPTW(ENV)
    fp32 = PolicyModel.create(MODEL, env.config)
    bf16_config = ModelConfig(**{**MODEL.__dict__, "matmul_dtype": "bfloat16"})
    bf16 = PolicyModel.create(bf16_config, env.config)
    params = jax.jit(fp32.init)(jax.random.key(2))
    shapes = jax.eval_shape(bf16.init, jax.random.key(2))
    chex.assert_trees_all_equal_shapes_and_dtypes(params, shapes)
    _, ts = jax.jit(env.reset)(jax.random.key(4), 2, 6)
    obs = ts.observation
    l32, v32 = jax.jit(fp32.apply)(params, obs)

    def bf16_and_grad(p):  # one program: the outputs and a gradient through them
        loss = lambda p: jnp.sum(jnp.where(obs.action_mask, bf16.apply(p, obs)[0], 0.0))  # noqa: E731
        return bf16.apply(p, obs), jax.grad(loss)(p)

    (l16, v16), grads = jax.jit(bf16_and_grad)(params)
    assert l16.dtype == jnp.float32 and v16.dtype == jnp.float32
    mask = obs.action_mask
    np.testing.assert_array_equal(l16[~mask], jnp.finfo(jnp.float32).min)
    assert float(jnp.max(jnp.abs(l16 - l32)[mask])) < 0.1
    assert abs(float(v16 - v32)) < 0.1 * (1 + abs(float(v32)))
    assert float(jnp.max(jnp.abs(l16 - l32)[mask])) > 0  # the products did change
    for g in jax.tree.leaves(grads):
        assert g.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(g)))
    with pytest.raises(ValueError, match=r"ModelConfig\.matmul_dtype"):
        ModelConfig(matmul_dtype="float16")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_two_process_run_trains_and_only_process_0_writes(stages, tmp_path):
    """Two local processes (one CPU device each) join through jax.distributed, train
    two iterations on the global batch of 8 (4 episodes in each process) and write one
    run directory: one config, one metrics row per iteration, one checkpoint. The
    metrics are those of the one-process, two-device run of the same config (so the
    processes played the two halves of the same global batch, not one half twice)."""
    out = tmp_path / "run"
    args = [
        "train", "--stage", "expert", "--preset", "cpu", "--out", str(out),
        "--env.num-customers", "6", "--env.num-vehicles", "3", "--batch-size", "8",
        "--iterations", "2", "--chunk-iterations", "2", "--seed", "3", "--no-progress",
        "--model.variant", "fast", "--model.num-layers", "1", "--model.embed-dim", "8",
        "--model.ff-dim", "8", "--model.num-heads", "2",
    ]  # fmt: skip
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAXVRP_COMPILATION_CACHE": "off"}
    # one device per process: the suite's compile settings only, not its device count
    compile_flags = ("optimization_level", "fusion_emitters")
    flags = os.environ.get("XLA_FLAGS", "").split()
    opt = [f for f in flags if any(c in f for c in compile_flags)]
    env["XLA_FLAGS"] = " ".join(opt)
    port = _free_port()
    join = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id"]
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "jaxvrp.cli", *args, *join, str(i)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    try:
        logs = [p.communicate(timeout=300)[0] for p in procs]
    finally:  # one that failed would leave the other waiting for it
        for p in procs:
            p.kill()
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 0, log[-3000:]
    assert "results in" in logs[0] and "results in" not in logs[1]
    rows = read_metrics(out)
    assert [r["iteration"] for r in rows] == [1, 2]
    steps = sorted(p.name for p in (out / ckpt.CHECKPOINTS).iterdir())
    assert steps == ["2"]
    stored = ckpt.read_config(out)
    assert stored.num_devices == 2 and stored.batch_size == 8
    info = json.loads((out / ckpt.RUN_FILE).read_text())
    assert len(info["devices"]) == 2
    # The same config on this process's two devices: the same episodes and metrics.
    ref = make_train(stored).run(tmp_path / "ref", progress=False)
    ref_rows = read_metrics(tmp_path / "ref")
    for r, q in zip(rows, ref_rows, strict=True):
        assert r["reward"] == pytest.approx(q["reward"], rel=1e-5, abs=1e-5)
        assert r["loss"] == pytest.approx(q["loss"], rel=1e-4, abs=1e-5)
    # The checkpoint, saved replicated over the two processes' devices, loads here on one.
    _, params, _ = load_policy(out)
    assert {d.id for x in jax.tree.leaves(params) for d in x.devices()} == {0}
    assert max_diff(params, jax.device_get(ref.params)) < 1e-5
    # A run may go on on another device count: the two-device run resumed on one.
    one_device = dataclasses.replace(stored, num_devices=1, iterations=3)
    make_train(one_device).run(out, resume=True, progress=False)
    assert [r["iteration"] for r in read_metrics(out)] == [1, 2, 3]
    assert ckpt.read_config(out).num_devices == 1
