"""What each model costs per decision and per training iteration, and the ideal time on
an H100 from it (roofline), beside the time measured here.

For each model (the `fast` variant at width 32 `ModelConfig.small`, the `cpu` preset's
width 64 and the default width 128) at N = 50, M = 10, batch 512, fresh parameters:

- the loop-free programs one training iteration is made of, each compiled on its own
  and costed by XLA (`jaxvrp.policy.cost.program_cost`: FLOPs, bytes read and written by
  its top-level operations, kernels):
  - `episode`: the per-episode encoder (`init_cache`, vmapped over the batch);
  - `step`: one batched rollout step (the sampling policy's observation, forward and
    draw, then `env.step`), `decision` the policy alone, `env_step` the environment
    alone (the earliest-due rule's nodes);
  - `loss_pass`: forward and backward of the stage's loss (`Stage.loss`, through
    `PolicyModel.apply_batch`) on the recorded steps of one group of 128 episodes of
    the stage's own rollout (T steps, its longest episode); costed on a copy whose
    `apply_batch` runs them as one chunk (its loops at trip count 1, so XLA's count is
    the whole program's: every step of every episode, an upper bound of the real
    pass, which skips the chunks past a group's longest episode), timed as it runs in
    training (16-step rematerialised chunks); batch / 128 calls per iteration;
  - `expert_pass`: MACOPO's frozen expert on the same group (forward only, FO view);
- per iteration: `episode` + T x `step` + batch / 128 x (`loss_pass` + `expert_pass`),
  on the PO view of MACOPO (k2 in 10..20) and the FO view of the expert stage; the
  optimiser's step (a few passes over the parameters) is left out;
- the ideal seconds of each on an H100 SXM (FP32 67 TFLOP/s without tensor cores, HBM3
  3.35 TB/s; an H200's 4.8 TB/s when the run is on one): the larger of FLOPs / peak and
  bytes / bandwidth, with the kernel count beside it (each kernel costs a few
  microseconds of launch on a GPU, which no roofline shows);
- measured on the device this runs on: each program's time (best of `--repeats`), and
  the whole iteration (`jit(Stage.update)`) with its rollout (`jit(Stage.collect)`), so
  the rollout's share of an iteration is a measured figure.

    python benchmarks/roofline.py                      # results/roofline.{json,md}
    python benchmarks/roofline.py --models cpu --batch 128 --repeats 2   # quick
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, markdown_table, matmul_peak, timed, write_results

N, M, PO_K2 = 50, 10, 20
# Episodes per group (fixed here: `apply_batch`'s default for `fast` sizes its groups to
# a CPU core's cache; 128 is its `transformer` one), steps per chunk (its default).
GROUP, CHUNK = 128, 16
MODELS = ("small", "cpu", "default")
# (FP32 FLOP/s without tensor cores, memory bytes/s) from NVIDIA's data sheets.
DEVICES = {"H100 SXM": (67e12, 3.35e12), "H200": (67e12, 4.8e12)}


def _log(msg: str) -> None:
    print(f"[roofline] {msg}", file=sys.stderr, flush=True)


def model_config(name: str):
    from jaxvrp import ModelConfig, TrainConfig

    return {
        "small": ModelConfig.small(variant="fast"),
        "cpu": TrainConfig.preset("cpu").model,
        "default": ModelConfig(variant="fast"),
    }[name]


def stage_of(name: str, stage: str, batch: int):
    """`Stage` of model `name` at N, M: the expert stage (FO) or MACOPO (k2 in 10..20)."""
    from jaxvrp import EnvConfig, PolicyModel, TrainConfig
    from jaxvrp.train.stages import Stage

    kw = {"model": model_config(name), "env": EnvConfig(num_customers=N, num_vehicles=M),
          "batch_size": batch}  # fmt: skip
    expert_cfg = TrainConfig.preset("cpu", "expert", **kw)
    if stage == "expert":
        return Stage.create(expert_cfg)
    cfg = TrainConfig.preset("cpu", stage, k1_range=(M - 1, M - 1), k2_range=(10, PO_K2), **kw)
    return Stage.create(cfg, PolicyModel.create(expert_cfg.model, expert_cfg.stage_env))


def _stage_with(stage, **fixed):
    """`stage` with models whose `apply_batch` and `logits_at_nodes` take `fixed` (e.g.
    `chunk=steps`: the steps as one chunk)."""
    import dataclasses

    class Fixed(type(stage.model)):
        def apply_batch(self, *args, **kw):
            return super().apply_batch(*args, **{**kw, **fixed})

        def logits_at_nodes(self, *args, **kw):
            return super().logits_at_nodes(*args, **{**kw, **fixed})

    def swap(model):
        return None if model is None else Fixed(model.model_config, model.env_config)

    return dataclasses.replace(stage, model=swap(stage.model), expert=swap(stage.expert))


def programs(name: str, stage_name: str, batch: int):
    """{program: (fn, args, calls per iteration)} of one model and stage, and T."""
    import jax
    import jax.numpy as jnp

    from jaxvrp import make_earliest_due_feasible, make_sampling_policy

    stage = _stage_with(stage_of(name, stage_name, batch), group=GROUP)
    env, model = stage.env, stage.model
    params = model.init(jax.random.key(1))
    state = stage.init(jax.random.key(0), params)
    expert_params = None
    if stage.expert is not None:
        expert_params = stage.expert.init(jax.random.key(4))
    # A recorded batch (the stage's own rollout), its length, and one group of it.
    recorded, _, traj = jax.jit(stage.collect)(params, jax.random.key(5))
    t_steps = int(jnp.max(jnp.sum(traj.valid, axis=1)))
    chunks = math.ceil(t_steps / CHUNK)
    group = min(GROUP, batch)
    instances = jax.tree.map(lambda x: x[:group], recorded.instance)
    traj_g = jax.tree.map(lambda x: x[:group, : chunks * CHUNK], traj)
    beta1 = jnp.ones((), jnp.float32)
    # The same stage whose loss pass runs the group's steps as one chunk: its loops at
    # trip count 1, so XLA's count covers every step (the real pass, timed, runs the
    # same decisions in 16-step chunks; it skips chunks past the group's longest episode).
    one_chunk = _stage_with(stage, chunk=chunks * CHUNK, group=GROUP)

    log_mu = None
    if stage.expert is not None:
        log_mu = jax.jit(stage.expert_log_probs)(expert_params, instances, traj_g)[0]

    def loss_pass(st):
        return lambda p, inst, tr, lm: jax.grad(st.loss, has_aux=True)(p, inst, tr, lm, beta1)

    def expert_pass(st):
        return lambda ep, inst, tr: st.expert_log_probs(ep, inst, tr)

    k1, k2 = stage.sample_ks(jax.random.key(6))
    states, ts = jax.vmap(env.reset)(jax.random.split(jax.random.key(7), batch), k1, k2)
    pol = make_sampling_policy(model, params, view="po", record_logits=False)
    carry = pol.init_carry(states)
    keys = jax.random.split(jax.random.key(9), batch)
    rule = make_earliest_due_feasible(env.config)
    nodes = jax.vmap(lambda s, t: rule(None, s, t)[0])(states, ts)

    def step(p, keys, s, t, c):
        policy = make_sampling_policy(model, p, view="po", record_logits=False)

        def one(k, s, t, c):
            node, info, c = policy(k, s, t, c)
            return env.step(s, node), info

        return jax.vmap(one)(keys, s, t, c)

    def decision(p, keys, s, t, c):
        policy = make_sampling_policy(model, p, view="po", record_logits=False)
        return jax.vmap(policy)(keys, s, t, c)[:2]

    def episode(p, inst):
        return jax.vmap(model.init_cache, in_axes=(None, 0))(p, inst)

    scale = batch / group
    # program: (function timed, function costed, args, calls per iteration)
    out = {
        "episode": (episode, episode, (params, states.instance), 1.0),
        "step": (step, step, (params, keys, states, ts, carry), float(t_steps)),
        "decision": (decision, decision, (params, keys, states, ts, carry), None),
        "env_step": (jax.vmap(env.step), jax.vmap(env.step), (states, nodes), None),
        "loss_pass": (loss_pass(stage), loss_pass(one_chunk),
                      (params, instances, traj_g, log_mu), scale),
    }  # fmt: skip
    if stage.expert is not None:
        out["expert_pass"] = (expert_pass(stage), expert_pass(one_chunk),
                              (expert_params, instances, traj_g), scale)  # fmt: skip
    whole = {
        "collect": (jax.jit(stage.collect), (params, jax.random.key(8))),
        "update": (jax.jit(stage.update), (state, expert_params)),
    }
    return out, whole, {"T": t_steps, "chunks": chunks, "group": group, "scale": scale}


def measure(names, stages, batch: int, repeats: int, device: str) -> tuple[list, list]:
    import jax

    from jaxvrp.policy.cost import program_cost

    peak_flops, bandwidth = DEVICES[device]
    rows, iterations = [], []
    for name in names:
        for stage_name in stages:
            _log(f"{name} {stage_name}: compiling the programs")
            progs, whole, shape = programs(name, stage_name, batch)
            total_flops = total_bytes = total_ideal = total_measured = 0.0
            for prog, (fn, costed, args, calls) in progs.items():
                cost = program_cost(costed, *args)
                first, best, _ = timed(jax.jit(fn), *args, repeats=repeats)
                ideal = cost.roofline_s(peak_flops, bandwidth)
                rows.append({
                    "model": name, "stage": stage_name, "program": prog,
                    "batch": shape["group"] if prog.endswith("_pass") else batch,
                    "gflop": cost.flops / 1e9, "mbytes": cost.bytes / 1e6,
                    "kernels": cost.kernels, "loops": cost.loops,
                    "ideal_us": ideal * 1e6, "measured_ms": best * 1e3,
                    "first_call_s": first,
                    "calls_per_iteration": calls,
                })  # fmt: skip
                if calls is not None:
                    total_flops += cost.flops * calls
                    total_bytes += cost.bytes * calls
                    total_ideal += ideal * calls
                    total_measured += best * calls
            _log(f"{name} {stage_name}: timing the whole iteration")
            t_collect = timed(whole["collect"][0], *whole["collect"][1], repeats=repeats)
            t_update = timed(whole["update"][0], *whole["update"][1], repeats=repeats)
            iterations.append({
                "model": name, "stage": stage_name, "batch": batch, "T": shape["T"],
                "chunks": shape["chunks"], "gflop": total_flops / 1e9,
                "gbytes": total_bytes / 1e9, "ideal_ms": total_ideal * 1e3,
                "sum_of_programs_ms": total_measured * 1e3,
                "collect_ms": t_collect[1] * 1e3, "update_ms": t_update[1] * 1e3,
                "rollout_share": t_collect[1] / t_update[1],
                "update_compile_s": t_update[0],
            })  # fmt: skip
            del progs, whole
            jax.clear_caches()
    return rows, iterations


def device_name() -> str:
    import jax

    kind = jax.devices()[0].device_kind
    return "H200" if "H200" in kind else "H100 SXM"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS))
    p.add_argument("--stages", nargs="+", choices=("expert", "macopo"),
                   default=["expert", "macopo"])  # fmt: skip
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    if args.batch < 1 or args.batch % min(GROUP, args.batch):
        p.error(f"--batch must be a multiple of {GROUP} or at most {GROUP}; got {args.batch}")
    import jax

    started = time.time()
    device = device_name()
    gpu = jax.default_backend() == "gpu"
    peak = None if gpu else matmul_peak(2048)
    rows, iterations = measure(args.models, args.stages, args.batch, args.repeats, device)
    info = machine_info()
    dev = info["devices"][0] if gpu else f"{info['cpu']} ({info['cpu_count']} cores)"
    head = (
        f"N = {N}, M = {M}, fresh parameters, batch {args.batch}; measured on {dev}, jax "
        f"{info['jax']} ({info['backend']}), XLA_FLAGS={info['xla_flags']!r}, best of "
        f"{args.repeats}"
        + ("" if gpu else f"; this host's matmul peak in the same run {peak:.0f} GFLOP/s")
        + f". Ideal = max(FLOPs / {DEVICES[device][0] / 1e12:.0f} TFLOP/s, bytes / "
        f"{DEVICES[device][1] / 1e12:.2f} TB/s) on an {device}.\n\n"
    )
    table1 = markdown_table(
        ["model", "stage", "program", "batch", "GFLOP", "MB moved", "kernels", "loops",
         f"ideal {device} us", "measured ms", "calls / iteration"],
        [[r["model"], r["stage"], r["program"], r["batch"], f"{r['gflop']:.3g}",
          f"{r['mbytes']:.3g}", r["kernels"], r["loops"], f"{r['ideal_us']:.3g}",
          f"{r['measured_ms']:.3g}",
          "-" if r["calls_per_iteration"] is None else f"{r['calls_per_iteration']:.3g}"]
         for r in rows],
    )  # fmt: skip
    table2 = markdown_table(
        ["model", "stage", "T", "chunks", "GFLOP", "GB moved", f"ideal {device} ms",
         "programs' sum ms", "rollout ms", "iteration ms", "rollout share", "compile s"],
        [[r["model"], r["stage"], r["T"], r["chunks"], f"{r['gflop']:.3g}",
          f"{r['gbytes']:.3g}", f"{r['ideal_ms']:.3g}", f"{r['sum_of_programs_ms']:.4g}",
          f"{r['collect_ms']:.4g}", f"{r['update_ms']:.4g}", f"{r['rollout_share']:.2f}",
          f"{r['update_compile_s']:.1f}"] for r in iterations],
    )  # fmt: skip
    table = (
        head + "Programs (per call; `step`, `episode` and the chunks make up an iteration):"
        "\n\n" + table1 + "\n\nPer training iteration (the programs' count x calls; the "
        "whole iteration and its rollout measured as compiled for training):\n\n" + table2
    )
    payload = {
        "machine": info, "device_constants": {device: DEVICES[device]},
        "matmul_peak_gflops": peak, "batch": args.batch, "N": N, "M": M,
        "rows": rows, "iterations": iterations, "wall_s": time.time() - started,
    }  # fmt: skip
    path = write_results("roofline", payload, table, args.out)
    print(table)
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
