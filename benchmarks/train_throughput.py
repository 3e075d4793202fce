"""Training throughput: instances per second of full training iterations of each stage,
against the PyTorch anchor (RL4CO's AttentionModel, `rl4co_anchor.py`) run one after
the other on the same host.

A full iteration is what `Stage.update` does: the sampling rollout (the shared
`rollout`, one `lax.scan` of `max_steps` decisions; the scan skips its remaining steps
once every episode of the batch has ended), the frozen expert's forward on the FO view
(MACOPO), the forward and backward of the loss through `PolicyModel.apply_batch`, and
the optimiser updates of the parameters and of log beta1. Measured per stage (expert,
macopo, mapg) and model (`default`: `ModelConfig()` resolved, i.e. `fast` on CPU;
`cpu`: the `cpu` preset's small model) at batch 512, N=50, M=10; stage 2 with k1 = 9,
k2 = 20. Every figure states the live decisions per episode and the scanned steps (the
batch's longest episode): episode lengths depend on the policy, so `--trained DIR` (an
expert run directory of the `cpu` preset) gives the `cpu` model trained parameters (for
all three stages: its PO policy starts from the expert's parameters); without trained
parameters the lengths are those of a fresh policy.

Compile time (trace + XLA compile of one jitted chunk of `--chunk` iterations) is
reported apart from the steady time (best of `--repeats` calls of the compiled chunk
after a warm-up call). GFLOP/s: an estimate of the useful work from XLA's per-decision
counts (`jaxvrp.policy.cost.policy_flops`) times the live decisions (rollout; forward
of the trained view, and of the FO critic view in stage 2; backward = 2 x forward; the
expert's forward), over the matmul peak `jit(a @ b)` measured in the same run.

    python benchmarks/train_throughput.py                     # writes results/train_throughput.*
    python benchmarks/train_throughput.py --trained runs/cpu-expert --no-anchor
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (
    PROCESSES_SETUP,
    RESULTS,
    barrier,
    machine_info,
    markdown_table,
    matmul_peak,
    run_worker,
    run_workers,
    timed,
    write_results,
)

N, M, PO_K2 = 50, 10, 20
STAGES = ("expert", "macopo", "mapg")
MODELS = ("default", "cpu")


def _log(msg: str) -> None:
    print(f"[train_throughput] {msg}", file=sys.stderr, flush=True)


def stage_config(model_name: str, stage: str, batch: int, num_devices: int = 1):
    from jaxvrp import ModelConfig
    from jaxvrp.train import TrainConfig

    base = TrainConfig.preset("cpu" if model_name == "cpu" else "paper", stage)
    model = base.model if model_name == "cpu" else ModelConfig()
    k2 = None if stage == "expert" else (PO_K2, PO_K2)
    fields = {"model": model, "batch_size": batch, "k2_range": k2, "num_devices": num_devices}
    return TrainConfig(**{**base.__dict__, **fields})


def useful_flops(model, params, stage: str, live: float, batch: int) -> float:
    """Estimated FLOPs of one iteration (see the module docstring)."""
    from jaxvrp import EnvConfig
    from jaxvrp.policy.cost import policy_flops

    f = policy_flops(model, params, EnvConfig(max_k2=N if stage == "expert" else PO_K2))
    view = f["decision_fo"] if stage == "expert" else f["decision_po"]
    cache = f["episode_cache"]
    rollout = cache + live * view
    forward = cache + live * (view + (0.0 if stage == "expert" else f["decision_fo"]))
    expert = cache + live * f["decision_fo"] if stage == "macopo" else 0.0
    return batch * (rollout + 3 * forward + expert)


def measure(model_name: str, stage: str, args, trained) -> dict:
    import jax

    from jaxvrp.train.stages import Stage

    # The batch split over every device of the setup (TrainConfig.num_devices).
    devices = jax.device_count()
    config = stage_config(model_name, stage, args.batch, devices)
    expert_stage = Stage.create(stage_config(model_name, "expert", args.batch))
    stage_obj = Stage.create(config, expert_stage.model)
    init_params = trained if (trained is not None and model_name == "cpu") else None
    # (`PROCESSES_SETUP`: each process its own episodes, as the devices of a split batch)
    state = stage_obj.init(jax.random.key(args.rank), init_params)
    expert_params = None
    if stage == "macopo":
        expert_params = (
            init_params if init_params is not None else expert_stage.init(jax.random.key(1)).params
        )
    state, expert_params = stage_obj.replicate((state, expert_params))
    chunk = stage_obj.jit_chunk(donate=True)  # what `Trainer.run` calls
    t0 = time.perf_counter()
    compiled = chunk.lower(state, expert_params, args.chunk).compile()
    compile_s = time.perf_counter() - t0
    carried = [state]  # the state is donated: each call continues from the last

    def call():
        carried[0], metrics = compiled(carried[0], expert_params)
        return metrics

    barrier(args.barrier, f"{model_name}-{stage}", args.rank, args.world)
    first, best, metrics = timed(call, repeats=args.repeats)
    state = carried[0]
    live = float(metrics["decisions"].mean())
    scanned = float(metrics["max_decisions"].mean())
    per_iter = best / args.chunk
    flops = useful_flops(stage_obj.model, state.params, stage, live, args.batch)
    row = {
        "setup": PROCESSES_SETUP if args.barrier else args.worker,
        "num_devices": devices,
        "model": model_name,
        "variant": stage_obj.model.model_config.variant,
        "embed_dim": stage_obj.model.model_config.embed_dim,
        "params": stage_obj.model.num_params(state.params),
        "stage": stage,
        "trained_params": init_params is not None,
        "batch": args.batch,
        "k": "(9, 50)" if stage == "expert" else f"(9, {PO_K2})",
        "live_decisions": live,
        "scanned_steps": scanned,
        "max_steps": config.stage_env.max_steps,
        "compile_s": compile_s,
        "first_call_s": first,
        "s_per_iteration": per_iter,
        "instances_per_s": args.batch / per_iter,
        "gflop_per_iteration": flops / 1e9,
        "gflops": flops / per_iter / 1e9,
        "reward": float(metrics["reward"].mean()),
    }
    _log(
        f"{model_name} {stage}: {row['instances_per_s']:.0f} inst/s "
        f"({per_iter:.2f} s/it, compile {compile_s:.1f} s, live {live:.1f}, scanned {scanned:.0f})"
    )
    return row


def worker(args) -> dict:
    import jax

    trained = None
    if args.trained:
        from jaxvrp import TrainConfig, load_policy
        from jaxvrp.train.checkpoint import read_config, run_path

        cpu_model = TrainConfig.preset("cpu").model.resolved()
        run_model = read_config(run_path(args.trained)).model.resolved()
        if run_model != cpu_model:
            raise SystemExit(
                f"--trained {args.trained}: its model ({run_model}) is not the cpu preset's "
                f"({cpu_model}); pass a run of the cpu preset"
            )
        trained = load_policy(args.trained)[1]
        _log(f"trained cpu-model parameters from {args.trained}")
    peak_first = matmul_peak()
    rows = [measure(m, s, args, trained) for m in args.models for s in args.stages]
    peak = max(peak_first, matmul_peak())
    for r in rows:
        r["pct_peak"] = 100 * r["gflops"] / peak
    return {
        "machine": machine_info(),
        "peak_gflops": peak,
        "rows": rows,
        "devices": len(jax.devices()),
    }


def render(res: dict, anchor: dict | None) -> str:
    m = res["machine"]
    rate = anchor["instances_per_s"] if anchor else None
    headers = [
        "setup", "model", "stage", "k", "params", "live decisions / scanned steps", "inst/s",
        "s/iteration", "x RL4CO", "compile s", "GFLOP/s (est.)", "% of peak",
    ]  # fmt: skip
    rows = [
        [
            r.get("setup", "2-threads"),
            f"{r['model']} ({r['variant']}, D={r['embed_dim']})",
            r["stage"],
            r["k"],
            r["params"],
            f"{r['live_decisions']:.1f} / {r['scanned_steps']:.0f} of {r['max_steps']}"
            + ("" if r["trained_params"] else " (fresh params)"),
            r["instances_per_s"],
            r["s_per_iteration"],
            "-" if rate is None else f"{r['instances_per_s'] / rate:.2f}",
            r["compile_s"],
            r["gflops"],
            r["pct_peak"],
        ]
        for r in res["rows"]
    ]
    peaks = ", ".join(f"{k} {v['peak_gflops']:.1f}" for k, v in res["by_setup"].items())
    text = (
        f"CPU: {m['cpu']} ({m['cpu_count']} cores), jax {m['jax']} on {m['backend']}. "
        f"N={N}, M={M}, batch {res['rows'][0]['batch'] if res['rows'] else '-'} (the "
        "global batch in every setup). Setups, each its own process: `1-core` = one XLA "
        "device pinned to one core, one thread; `2-threads` = one device using both cores "
        "(XLA's default threads); `2-devices` = XLA_FLAGS=--xla_force_host_platform_device"
        "_count=2, the batch split over both devices (`TrainConfig.num_devices = 2`, "
        "`jax.sharding`, GSPMD), XLA's default threads; `2-devices-1-thread` = the same "
        "with --xla_cpu_multi_thread_eigen=false (each device runs its part on its own "
        f"thread); `{PROCESSES_SETUP}` = two `1-core` processes, one per core, each on half "
        "the batch, timed at the same moments, instances/s summed: data parallelism with "
        "no communication, the ceiling for two devices on this host. Matmul peak "
        f"(GFLOP/s, one device) in this run: {peaks}."
        "\n\n" + markdown_table(headers, rows) + "\n\n" + scaling_table(res["rows"])
    )
    if anchor:
        text += (
            f"\n\nAnchor, run right after in its own venv: RL4CO {anchor.get('versions', {})}"
            f" AttentionModel on CVRPTW-{anchor.get('num_loc', N)}, batch "
            f"{anchor.get('batch', 512)}, {anchor.get('threads')} torch threads: "
            f"**{rate:.1f} instances/s** (best step {anchor['step_s_best']:.2f} s, median "
            f"{anchor['step_s_median']:.2f} s; {anchor.get('episode_steps')} decoding steps)."
        )
    return text


def scaling_table(rows: list[dict]) -> str:
    """Instances/s of each stage by setup, as multiples of the one-device setups."""
    setups = list(dict.fromkeys(r["setup"] for r in rows))
    by = {(r["model"], r["stage"], r["setup"]): r["instances_per_s"] for r in rows}
    headers = ["model", "stage", *[f"{s} inst/s" for s in setups]]
    refs = [s for s in ("1-core", "2-threads") if s in setups]
    devices = [s for s in setups if s.startswith("2-devices")]
    pairs = [(s, ref) for s in [*devices, PROCESSES_SETUP] if s in setups for ref in refs]
    if PROCESSES_SETUP in setups:  # how close two devices come to the ceiling
        pairs += [(s, PROCESSES_SETUP) for s in devices]
    headers += [f"{s} / {ref}" for s, ref in pairs]
    out = []
    for model, stage in dict.fromkeys((r["model"], r["stage"]) for r in rows):
        line = [model, stage, *[by.get((model, stage, s), float("nan")) for s in setups]]
        line += [
            f"{by[(model, stage, s)] / by[(model, stage, ref)]:.2f}x"
            if (model, stage, s) in by and (model, stage, ref) in by
            else "-"
            for s, ref in pairs
        ]
        out.append(line)
    return "Scaling (same run, same global batch):\n\n" + markdown_table(headers, out)


def half_batch(extra: list[str], batch: int) -> list[str]:
    if batch % 2:
        raise ValueError(f"{PROCESSES_SETUP} splits the batch in two; --batch {batch} is odd")
    i = extra.index("--batch")
    return [*extra[: i + 1], str(batch // 2), *extra[i + 2 :]]


def combine(parts: list[dict]) -> dict:
    """`PROCESSES_SETUP`: one row per stage from each process's row at half the batch:
    instances/s summed, seconds per iteration the slower process's."""
    rows = []
    for same in zip(*(part["rows"] for part in parts), strict=True):
        row = dict(same[0])
        row["batch"] = sum(r["batch"] for r in same)
        row["instances_per_s"] = sum(r["instances_per_s"] for r in same)
        row["s_per_iteration"] = max(r["s_per_iteration"] for r in same)
        row["gflops"] = sum(r["gflops"] for r in same)
        row["pct_peak"] = sum(r["pct_peak"] for r in same) / len(same)
        row["live_decisions"] = sum(r["live_decisions"] for r in same) / len(same)
        row["scanned_steps"] = max(r["scanned_steps"] for r in same)
        row["compile_s"] = max(r["compile_s"] for r in same)
        rows.append(row)
    peak = min(part["peak_gflops"] for part in parts)
    return {"machine": parts[0]["machine"], "devices": 1, "peak_gflops": peak, "rows": rows}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--worker", help=argparse.SUPPRESS)  # the core setup (common.run_worker)
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--chunk", type=int, default=2, help="iterations per jitted chunk")
    p.add_argument("--repeats", type=int, default=2, help="timed chunk calls (best counts)")
    p.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
    p.add_argument("--stages", nargs="+", default=list(STAGES), choices=STAGES)
    p.add_argument(
        "--setups",
        nargs="+",
        default=["1-core", "2-threads", "2-devices", "2-devices-1-thread", PROCESSES_SETUP],
        choices=["1-core", "2-threads", "2-devices", "2-devices-1-thread", PROCESSES_SETUP],
        help="core setups, each in its own process (see the table's header)",
    )
    p.add_argument("--barrier", help=argparse.SUPPRESS)  # PROCESSES_SETUP's workers
    p.add_argument("--rank", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--world", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--trained", type=Path, help="cpu-preset expert run directory")
    p.add_argument("--no-anchor", action="store_true", help="skip the RL4CO anchor")
    p.add_argument("--anchor-steps", type=int, default=5)
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args()
    if args.worker:
        print(json.dumps(worker(args)))
        return
    t0 = time.perf_counter()
    extra = [
        "--batch", str(args.batch), "--chunk", str(args.chunk), "--repeats", str(args.repeats),
        "--models", *args.models, "--stages", *args.stages,
    ]  # fmt: skip
    if args.trained:
        extra += ["--trained", str(args.trained)]
    res: dict = {"rows": [], "by_setup": {}}
    for setup in args.setups:
        _log(f"setup {setup} ...")
        if setup == PROCESSES_SETUP:
            part = combine(run_workers(__file__, [half_batch(extra, args.batch)] * 2))
        else:
            part = run_worker(__file__, setup, extra)
        res["machine"] = part["machine"]
        res["rows"] += part["rows"]
        res["by_setup"][setup] = {k: part[k] for k in ("machine", "devices", "peak_gflops")}
    anchor = None
    if not args.no_anchor:
        _log("RL4CO anchor ...")
        cmd = [sys.executable, str(Path(__file__).with_name("rl4co_anchor.py"))]
        cmd += [
            "--steps",
            str(args.anchor_steps),
            "--batch",
            str(args.batch),
            "--out",
            str(args.out),
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise RuntimeError(f"rl4co_anchor failed:\n{proc.stderr[-3000:]}")
        anchor = json.loads(proc.stdout.strip().splitlines()[-1])
    text = (
        render(res, anchor)
        + f"\n\nTotal benchmark time: {(time.perf_counter() - t0) / 60:.1f} min."
    )
    path = write_results("train_throughput", {"jaxvrp": res, "anchor": anchor}, text, args.out)
    print(text)
    print(f"\nwrote {path} and {path.with_suffix('.md')}")


if __name__ == "__main__":
    main()
