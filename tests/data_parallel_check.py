"""Run by `test_train.py` in a subprocess, split into two host devices the way the
`jaxvrp` command does it (before jax starts, so not in the suite's own process), with
the directory for its runs as its argument. Prints one JSON object:
a two-device MACOPO iteration against the same iteration assembled by hand from the two
devices' own gradients, and a two-device run resumed after its first iteration against
an uninterrupted one."""

from __future__ import annotations

import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from jaxvrp import EnvConfig, ModelConfig, PolicyModel
from jaxvrp.cli import split_cpu_devices
from jaxvrp.train import TrainConfig, make_train
from jaxvrp.train import checkpoint as ckpt
from jaxvrp.train.stages import Stage


def max_abs_diff(a, b) -> float:
    return max(jax.tree.leaves(jax.tree.map(lambda x, y: float(jnp.max(jnp.abs(x - y))), a, b)))


def checksum(tree) -> float:
    """The sum of |x| over every leaf, in float64 (identical for identical leaves)."""
    return float(sum(np.abs(np.asarray(x, np.float64)).sum() for x in jax.tree.leaves(tree)))


def equal(a, b) -> bool:
    return all(jax.tree.leaves(jax.tree.map(lambda x, y: bool(np.array_equal(x, y)), a, b)))


def main() -> None:
    split_cpu_devices(2)
    assert jax.local_device_count() == 2, jax.devices()
    env = EnvConfig(num_customers=6, num_vehicles=3)
    # The smallest model (compile time is most of this check's time).
    model = ModelConfig(variant="fast", num_layers=1, embed_dim=8, ff_dim=8, num_heads=2)
    base = dict(env=env, model=model, batch_size=8, num_devices=2, target_divergence=0.1)
    config = TrainConfig.preset("cpu", "macopo", k2_range=(2, 4), **base)
    expert_config = TrainConfig.preset("cpu", "expert", env=env, model=model)
    expert_model = PolicyModel.create(config.model, expert_config.stage_env)
    expert_params = expert_model.init(jax.random.key(7))
    stage = Stage.create(config, expert_model)
    state = stage.init(jax.random.key(0))

    chunk = jax.jit(lambda s, e: stage.run_chunk(s, e, 1))
    expert_on_both = stage.replicate(expert_params)
    new, metrics = chunk(stage.replicate(state), expert_on_both)
    # The state that shard_map returns as replicated must be the same on both devices
    # (out_specs P() would silently keep device 0's copy): after two iterations, every
    # leaf (parameters, optimiser states, log beta1, key) is equal shard by shard.
    after_two, _ = chunk(new, expert_on_both)
    replicas_equal = all(
        all(np.array_equal(x.addressable_shards[0].data, sh.data) for sh in x.addressable_shards)
        and len(x.addressable_shards) == 2
        for x in jax.tree.leaves(after_two)
    )

    # By hand, on one device: each device's gradient from its own folded key, averaged.
    key = jax.random.wrap_key_data(state.key)
    key, k_collect = jax.random.split(key)
    grads_fn = jax.jit(stage.gradients)
    per_device = [
        grads_fn(state.params, state.log_beta1, expert_params, jax.random.fold_in(k_collect, i))
        for i in range(2)
    ]
    mean = jax.tree.map(lambda a, b: (a + b) / 2, per_device[0], per_device[1])
    ref, ref_metrics = jax.jit(stage.apply_gradients)(state, *mean, key)

    out = {
        "grad_norm": [float(metrics["grad_norm"][0]), float(ref_metrics["grad_norm"])],
        "reward": [float(metrics["reward"][0]), float(ref_metrics["reward"])],
        "kl": [float(metrics["kl"][0]), float(ref_metrics["kl"])],
        "log_beta1": [float(new.log_beta1), float(ref.log_beta1)],
        "params_diff": max_abs_diff(new.params, ref.params),
        "update_size": max_abs_diff(ref.params, state.params),
        "devices_differ": max_abs_diff(per_device[0][0], per_device[1][0]),
        "max_decisions": [
            float(metrics["max_decisions"][0]),
            max(float(m["max_decisions"]) for _, m in per_device),
        ],
        "local_batch": int(stage.sample_ks(jax.random.key(0))[0].shape[0]),
        "replicas_equal": bool(replicas_equal),
        "log_beta1_moved_twice": float(after_two.log_beta1) != float(new.log_beta1),
    }

    # A two-device run (expert stage, trainer path: replicate, save, restore) resumed
    # after its first iteration ends where an uninterrupted one does.
    run = TrainConfig.preset(
        "cpu", "expert", iterations=2, chunk_iterations=1, checkpoint_every=1, **base
    )
    tmp = sys.argv[1]  # the test loads `whole` again, on one device
    whole = make_train(run).run(f"{tmp}/whole", progress=False)
    make_train(TrainConfig(**dict(run.__dict__, iterations=1))).run(f"{tmp}/cut", progress=False)
    resumed = make_train(run).run(f"{tmp}/cut", resume=True, progress=False)
    restored = ckpt.restore_checkpoint(f"{tmp}/cut", jax.eval_shape(make_train(run).init_state))
    out["resume_equal"] = equal(whole.params, resumed.params)
    out["restored_equal"] = equal(whole.params, restored.params)
    out["params_checksum"] = checksum(whole.params)
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
