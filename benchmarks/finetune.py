"""A shipped expert, trained on at another problem size: the policy gradient of stage 1
from its parameters (`TrainConfig.init_from`), the cpu preset otherwise (batch 256, two
host devices, cosine schedule), then greedy on the fixed instances (seed 12345) of the
rolling-horizon sweeps, against the source expert and the rolling horizon (0.02 s a
re-plan, benchmarks/results/scale/rolling-m*/), paired, on 200 instances, and against the
source on 1,000 (the instances of the shipped policies' figures.json).

    python benchmarks/finetune.py --source cpu-expert-m5 --setting 100:10 \\
        --iterations 400 --learning-rate 3e-4 --seed 7    # about 15 minutes here

The same run from the command line: `jaxvrp train --stage expert --init-from SOURCE
--env.num-customers N --env.num-vehicles M --iterations I --learning-rate LR
--lr-schedule cosine --num-devices 2 --seed S --out RUN`. The run goes to `--runs`
(kill-safe: a rerun resumes it); results to `--out`: finetune.json and finetune.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import greedy_rewards, machine_info, markdown_table, paired, rolling_rewards, stamp

from jaxvrp import VRPTW, EnvConfig, parallel
from jaxvrp.eval import fixed_instances, load_for
from jaxvrp.train import TrainConfig, make_train, read_metrics

ROOT = Path(__file__).resolve().parent


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--source", default="cpu-expert-m5", help="run directory or shipped name")
    p.add_argument("--setting", default="100:10", help="N:M to train and evaluate at")
    p.add_argument("--iterations", type=int, default=400)
    p.add_argument("--learning-rate", type=float, default=3e-4)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--runs", type=Path, default=Path("runs/finetune"))
    p.add_argument("--out", type=Path, default=ROOT / "results/finetune")
    args = p.parse_args(argv)
    parallel.split_cpu_devices(2)
    n, m = (int(x) for x in args.setting.split(":"))
    env_config = EnvConfig().at_size(n, m)
    config = TrainConfig.preset(
        "cpu", "expert", env=env_config, init_from=args.source, iterations=args.iterations,
        learning_rate=args.learning_rate, lr_schedule="cosine", num_devices=2, seed=args.seed,
    )  # fmt: skip
    name = f"{Path(args.source).name}-n{n}-m{m}-i{args.iterations}-lr{args.learning_rate:g}"
    run = args.runs / f"{name}-s{args.seed}"
    make_train(config).run(run, resume=(run / "config.json").exists())
    rows = read_metrics(run)
    minutes = sum(config.batch_size / r["chunk_instances_per_s"] for r in rows) / 60

    env = VRPTW(env_config)
    rewards = {}
    for num in (200, 1000):
        instances = fixed_instances(env_config, num, 12345)
        for label, policy in (("source", args.source), ("fine-tuned", str(run))):
            loaded = load_for(policy, env_config)
            rewards[label, num] = greedy_rewards(env, loaded.model, loaded.params, instances)
    rolling = rolling_rewards(n, m)
    result = {
        "source": args.source, "run": str(run), "N": n, "M": m, "iterations": args.iterations,
        "learning_rate": args.learning_rate, "seed": args.seed, "train_minutes": minutes,
        "machine": machine_info(), "stamp": stamp(),
        "mean": {f"{k[0]} {k[1]}": float(v.mean()) for k, v in rewards.items()},
        **{f"fine_tuned_minus_source_{k}": paired(rewards["fine-tuned", k], rewards["source", k])
           for k in (200, 1000)},
        "fine_tuned_minus_rolling_200": paired(rewards["fine-tuned", 200], rolling),
        "source_minus_rolling_200": paired(rewards["source", 200], rolling),
    }  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    results_path = args.out / "finetune.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {}
    results[run.name] = result
    results_path.write_text(json.dumps(results, indent=1))
    table = []
    for r in results.values():
        mean, ci = r["mean"], "{:+.2f} +- {:.2f}".format
        table.append([
            r["source"], f"N = {r['N']}, M = {r['M']}", r["iterations"], r["learning_rate"],
            r["seed"], f"{r['train_minutes']:.1f}", f"{mean['source 200']:.2f}",
            f"{mean['fine-tuned 200']:.2f}", ci(*r["fine_tuned_minus_rolling_200"]),
            f"{mean['source 1000']:.2f}", f"{mean['fine-tuned 1000']:.2f}",
            ci(*r["fine_tuned_minus_source_1000"]),
        ])  # fmt: skip
    headers = [
        "source", "setting", "iterations", "lr", "seed", "train min", "source (200)",
        "fine-tuned (200)", "- RH 0.02 s (200)", "source (1,000)", "fine-tuned (1,000)",
        "- source (1,000)",
    ]  # fmt: skip
    text = (
        "Greedy, full view, fixed instances (seed 12345); paired 95% intervals; "
        f"measured on {result['machine'].get('cpu', '?')}.\n\n" + markdown_table(headers, table)
    )
    (args.out / "finetune.md").write_text(text + "\n")
    print(text, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
