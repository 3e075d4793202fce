"""The decision path: live decisions per second of `jaxvrp.rollout` driven by each model,
against the earliest-due rule (the environment's own pace), in one process.

For each view (PO: k1 = M-1 = 9, k2 = 20 of `EnvConfig(max_k2=20)`; FO: K2 = N) and each
policy (the earliest-due rule; the `fast` model at width 32 (`ModelConfig.small`), the
`cpu` preset's width 64 and the default width 128, fresh parameters, greedy or sampled):
a jitted greedy/sampling rollout from `batch_reset` (batch 512, N = 50, M = 10, the
whole episode), `record_logits=False`. Reported: live decisions, the batched steps the
scan ran (its longest episode), the time per batched step, live decisions/s and their
share of the rule's in the same run; compile time apart.

`--baseline-src DIR` (another jaxvrp checkout) compiles the same rollouts from that code
in the same process (its package copied under the name `jaxvrp_base`) and times both
interleaved, best of `--rounds`: the host's speed drifts between and within processes,
so only an in-process ratio is a figure. `--profile` traces one rollout per row
(`jax.profiler`, XLA:CPU thunk events) and sums the kernel time per batched step by the
named scope of each kernel's op (`policy/observation`, `policy/forward`,
`policy/sample`, `env_step`, the per-episode encoder, the rest), with the kernels per
step: the time goes to the number of kernels and the bytes they move.

    python benchmarks/decision_path.py                    # results/decision_path.*
    python benchmarks/decision_path.py --baseline-src /tmp/old --profile
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import baseline_package, machine_info, markdown_table, write_results

N, M, PO_K2 = 50, 10, 20
MODELS = ("small", "cpu", "default")


def _log(msg: str) -> None:
    print(f"[decision_path] {msg}", file=sys.stderr, flush=True)


def build(pkg, view: str, policy: str, mode: str, batch: int):
    """(jitted rollout returning `valid` [B, T], its args) for one row."""
    import importlib

    import jax

    train_config = importlib.import_module(pkg.__name__ + ".train.config")
    cfg = pkg.EnvConfig(num_customers=N, num_vehicles=M, max_k2=PO_K2 if view == "po" else None)
    env = pkg.VRPTW(cfg)
    state, ts = pkg.batch_reset(env, jax.random.key(2), batch, M - 1, PO_K2 if view == "po" else N)
    if policy == "edd":
        rule = pkg.make_earliest_due_feasible(cfg)
        fn = jax.jit(lambda key, s, t: pkg.rollout(env, rule, key, s, t)[2].valid)
        return fn, (jax.random.key(3), state, ts)
    model_config = {
        "small": pkg.ModelConfig.small(variant="fast"),
        "cpu": train_config.TrainConfig.preset("cpu").model,
        "default": pkg.ModelConfig(variant="fast"),
    }[policy]
    model = pkg.PolicyModel.create(model_config, cfg)
    params = model.init(jax.random.key(1))
    make = pkg.make_greedy_policy if mode == "greedy" else pkg.make_sampling_policy

    def run(params, key, s, t):
        pol = make(model, params, view="po", record_logits=False)
        return pkg.rollout(env, pol, key, s, t, carry=pol.init_carry(s))[2].valid

    return jax.jit(run), (params, jax.random.key(3), state, ts)


def group(op: str) -> str:
    """The part of a rollout step a kernel's op name belongs to."""
    if "encode" in op:
        return "encoder (per episode)"
    scopes = {"/observation/": "policy/observation", "/forward/": "policy/forward",
              "/sample/": "policy/sample", "env_step": "env_step"}  # fmt: skip
    for scope, label in scopes.items():
        if scope in op:
            return label
    return "policy (other)" if "policy" in op else "rollout (other)"


def profile(fn, args, steps: int) -> dict:
    """Kernel time per batched step by part, and kernels per step, from a trace."""
    import jax

    compiled = fn.lower(*args).compile()
    text = compiled.as_text()
    instructions = set(re.findall(r"^\s*%?([\w.\-]+) = ", text, re.M))
    op_name = r'^\s*%?([\w.\-]+) = [^\n]*?metadata=\{op_name="([^"]+)"'
    names = dict(re.findall(op_name, text, re.M))
    jax.block_until_ready(compiled(*args))
    trace_dir = tempfile.mkdtemp(prefix="decision_path_trace_")
    jax.profiler.start_trace(trace_dir, create_perfetto_trace=True)
    jax.block_until_ready(compiled(*args))
    jax.profiler.stop_trace()
    path = sorted(glob.glob(f"{trace_dir}/plugins/profile/*/perfetto_trace.json.gz"))[-1]
    events = json.load(gzip.open(path))
    events = events["traceEvents"] if isinstance(events, dict) else events
    per_group: dict[str, float] = collections.defaultdict(float)
    kernels = 0
    for e in events:
        name = e.get("name", "")
        if e.get("ph") != "X" or name not in instructions:  # a kernel (thunk) of the program
            continue
        per_group[group(names.get(name, ""))] += e.get("dur", 0.0)
        kernels += 1
    shutil.rmtree(trace_dir, ignore_errors=True)
    return {
        "kernels_per_step": kernels / steps,
        "us_per_step": {g: t / steps for g, t in sorted(per_group.items())},
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--models", nargs="+", default=list(MODELS), choices=MODELS)
    p.add_argument("--views", nargs="+", default=["po", "fo"], choices=["po", "fo"])
    p.add_argument("--modes", nargs="+", default=["greedy", "sample"], choices=["greedy", "sample"])
    p.add_argument("--rounds", type=int, default=8, help="interleaved timed runs per row")
    p.add_argument("--baseline-src", type=Path, help="another jaxvrp checkout to time beside")
    p.add_argument("--profile", action="store_true", help="kernel time per part (trace)")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()

    import importlib

    import jax

    import jaxvrp

    codes = {"this": jaxvrp}
    if args.baseline_src:
        codes["baseline"] = importlib.import_module(baseline_package(args.baseline_src))
    rows = []
    for view in args.views:
        edd_rate = None
        cases = [("edd", "greedy")] + [(m, mode) for m in args.models for mode in args.modes]
        for policy, mode in cases:
            built, row = {}, {"view": view, "policy": policy, "mode": mode}
            for tag, pkg in codes.items():
                fn, fargs = build(pkg, view, policy, mode, args.batch)
                t0 = time.perf_counter()
                fn = fn.lower(*fargs).compile()
                row[f"{tag}_compile_s"] = time.perf_counter() - t0
                valid = fn(*fargs)
                built[tag] = (fn, fargs, int(valid.sum()), int(valid.sum(1).max()))
            best = dict.fromkeys(codes, float("inf"))
            for _ in range(args.rounds):
                for tag, (fn, fargs, _, _) in built.items():
                    t0 = time.perf_counter()
                    jax.block_until_ready(fn(*fargs))
                    best[tag] = min(best[tag], time.perf_counter() - t0)
            live, steps = built["this"][2], built["this"][3]
            row.update(live_decisions=live, batched_steps=steps)
            row["ms_per_step"] = best["this"] / steps * 1e3
            row["live_decisions_per_s"] = live / best["this"]
            if policy == "edd":
                edd_rate = row["live_decisions_per_s"]
            row["share_of_edd"] = row["live_decisions_per_s"] / edd_rate
            if "baseline" in built:
                row["baseline_ms_per_step"] = best["baseline"] / built["baseline"][3] * 1e3
                row["baseline_live_decisions"] = built["baseline"][2]
                row["this_over_baseline_time"] = best["this"] / best["baseline"]
            if args.profile:
                fn, fargs = build(jaxvrp, view, policy, mode, args.batch)
                row["profile"] = profile(fn, fargs, steps)
            _log(
                f"{view} {policy} {mode}: {row['ms_per_step']:.2f} ms/step, "
                f"{row['live_decisions_per_s']:,.0f} live decisions/s "
                f"({row['share_of_edd']:.3f} of the rule)"
                + (f", x{row['this_over_baseline_time']:.3f} of the baseline's time"
                   if "baseline" in built else "")
            )  # fmt: skip
            rows.append(row)

    machine = machine_info()
    headers = ["view", "policy", "mode", "live decisions", "batched steps", "ms / step",
               "live decisions/s", "share of the rule", "compile s"]  # fmt: skip
    table_rows = [[r["view"], r["policy"], r["mode"], r["live_decisions"], r["batched_steps"],
                   r["ms_per_step"], r["live_decisions_per_s"], r["share_of_edd"],
                   r["this_compile_s"]] for r in rows]  # fmt: skip
    if args.baseline_src:
        headers += ["baseline ms / step", "this / baseline (time)"]
        for tr, r in zip(table_rows, rows, strict=True):
            tr += [r["baseline_ms_per_step"], r["this_over_baseline_time"]]
    parts = [
        f"Batch {args.batch}, N = {N}, M = {M}, fresh parameters, `record_logits=False`; "
        f"best of {args.rounds} interleaved runs per row. {machine['cpu']} "
        f"({machine['cpu_count']} cores), jax {machine['jax']} on {machine['backend']}, "
        "one device.",
        "",
        markdown_table(headers, table_rows),
    ]
    if args.profile:
        groups = sorted({g for r in rows for g in r["profile"]["us_per_step"]})
        parts += [
            "",
            "Kernel time per batched step (us, summed over both threads) by part, and kernels "
            "per step, from one traced rollout per row:",
            "",
            markdown_table(
                ["view", "policy", "mode", "kernels / step", *groups],
                [
                    [
                        r["view"],
                        r["policy"],
                        r["mode"],
                        r["profile"]["kernels_per_step"],
                        *[r["profile"]["us_per_step"].get(g, 0.0) for g in groups],
                    ]
                    for r in rows
                ],
            ),
        ]
    table = "\n".join(parts)
    path = write_results("decision_path", {"machine": machine, "rows": rows}, table, args.out)
    print(table)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
