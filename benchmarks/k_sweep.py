"""Time of the full k-sweep protocol (docs/evaluation.md) for one trained policy.

Both grids (k1 = 1..M-1 at k2 = N; ten k2 up to N at k1 = M-1), N = 50 and N = 100,
1,000 fixed instances each, greedy decoding, with the FO expert on the same instances
(its ratio and the TV distance need it). Every method is compiled once per problem size
(ahead of time, timed apart) and then run for every view; the heuristics and the PyVRP
hindsight reference are timed apart (the hindsight reference on `--hindsight-instances`
instances, its time per instance stated). The matmul peak of the same run is the anchor
of the absolute figures (the host's speed drifts between days).

    python benchmarks/k_sweep.py [--run cpu-macopo-k2] [--instances 1000] [--sizes 50 100]
        [--hindsight-time 0.2 --hindsight-instances 50] [--out DIR] [SweepConfig fields]

The sweep's settings are `jaxvrp.SweepConfig`'s, as options generated from its fields
(those of `jaxvrp evaluate`).

Writes k_sweep.json and k_sweep.md (under results/ by default).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, machine_info, markdown_table, matmul_peak, write_results


def main() -> None:
    from jaxvrp.cli import add_sweep_options, sweep_config_from_args

    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="Every SweepConfig field is an option, as in `jaxvrp evaluate`.",
    )
    p.add_argument("--run", default="cpu-macopo-k2", help="run directory or shipped name")
    p.add_argument("--hindsight-time", type=float, default=0.2, help="s per instance; 0 = skip")
    p.add_argument("--hindsight-instances", type=int, default=50)
    p.add_argument("--out", type=Path, default=RESULTS)
    fields = add_sweep_options(p)
    args = p.parse_args()
    config = sweep_config_from_args(args, fields)

    import jax

    from jaxvrp.parallel import split_cpu_devices

    split_cpu_devices(config.num_devices)

    from jaxvrp.eval import default_expert, fixed_instances, k_sweep
    from jaxvrp.train.checkpoint import read_config, run_path

    expert = config.expert or default_expert(args.run)
    config = dataclasses.replace(config, expert=expert)
    peak_before = matmul_peak()
    t0 = time.perf_counter()
    result = k_sweep([args.run], config)
    sweep_s = time.perf_counter() - t0
    hindsight = []
    if args.hindsight_time > 0:
        from jaxvrp.eval.hindsight import hindsight_reference

        base = read_config(run_path(args.run)).env
        for i, n in enumerate(config.sizes):  # the sets of the sweep: its sizes and fleets
            cfg = base.at_size(n, config.fleet(i, base.num_vehicles))
            inst = fixed_instances(cfg, args.hindsight_instances, config.seed)
            t = time.perf_counter()
            hs = hindsight_reference(cfg, inst, args.hindsight_time, progress=False)
            hindsight.append({
                "N": n, "instances": args.hindsight_instances,
                "time_limit_s": args.hindsight_time, "wall_s": time.perf_counter() - t,
                "solver_s_per_instance": hs["seconds_per_instance"],
                "mean_reward": float(hs["reward"].mean()), "late": int(hs["late"].sum()),
            })  # fmt: skip
    peak_after = matmul_peak()

    by_set: dict[str, dict] = {}
    for t in result.timings:
        s = by_set.setdefault(t["set"], {"policy": 0.0, "baselines": 0.0, "compiles": 0})
        part = "baselines" if t["method"] in ("random", "nearest_feasible",
                                              "earliest_due_feasible") else "policy"  # fmt: skip
        s[part] += t["compile_s"] + t["run_s"]
        s["compiles"] += int(t["compile_s"] > 0.5)
    policy_total = sum(s["policy"] for s in by_set.values())
    rows = [
        [t["set"], t["method"], t["views_run"], t["instances"], t["compile_s"], t["run_s"],
         t["run_s"] / max(1, t["views_run"])]
        for t in result.timings
    ]  # fmt: skip
    table = markdown_table(
        ["set", "method", "views", "instances", "compile s", "run s", "s per view"], rows
    )
    facts = machine_info()
    lines = [
        f"# k-sweep timing: {args.run} (expert {expert})",
        "",
        f"{facts['cpu']}, {facts['cpu_count']} cores, {facts['backend']} "
        f"({len(facts['devices'])} device(s), the instances split over {config.num_devices}; "
        f"XLA_FLAGS {facts['xla_flags'] or 'none'}); jax {facts['jax']}. "
        f"Matmul peak in this run: {peak_before:.1f} / {peak_after:.1f} GFLOP/s (before / "
        "after).",
        "",
        "Whole sweep (policy with the expert watching for TV, the expert"
        + ("" if not config.baselines else ", the heuristics")
        + f"; "
        f"sizes {config.sizes}, {config.instances} instances): {sweep_s:.1f} s. "
        f"The policy and the expert alone (compile + run, all sizes): {policy_total:.1f} s "
        f"(target: under 300 s).",
        "",
        table,
    ]
    if hindsight:
        lines += ["", "Hindsight reference (PyVRP, one process):", "",
                  markdown_table(["N", "instances", "limit s", "solver s/instance",
                                  "mean reward", "late visits"],
                                 [[h["N"], h["instances"], h["time_limit_s"],
                                   h["solver_s_per_instance"], h["mean_reward"], h["late"]]
                                  for h in hindsight])]  # fmt: skip
    text = "\n".join(lines)
    payload = {
        "machine": facts, "run": args.run, "expert": expert, "sizes": config.sizes,
        "instances": config.instances, "seed": config.seed, "sweep_s": sweep_s,
        "policy_and_expert_s": policy_total, "by_set": by_set, "timings": result.timings,
        "hindsight": hindsight, "matmul_gflops": [peak_before, peak_after],
        "devices": jax.local_device_count(),
        "config": dataclasses.asdict(config),
        "num_devices": config.num_devices,
    }  # fmt: skip
    path = write_results("k_sweep", payload, text, args.out)
    print(text)
    print(f"\nwrote {path} and {path.with_suffix('.md')}")


if __name__ == "__main__":
    main()
