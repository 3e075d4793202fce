"""The policy gradient's baseline, A/B: today's critic (A = R_t - V(s_t)) against the
shared baselines over K rollouts of each instance (`TrainConfig.baseline`,
`rollouts_per_instance`, `augment`), at equal batch and iterations (so at equal work:
the same episodes an iteration, each arm's wall time measured and stated).

Recipes (each arm changes only the baseline fields):
- expert, N = 50, M = 5 and N = 100, M = 10: the cpu preset with the cosine schedule on
  two host devices (batch 256, 2,100 iterations; the recipe the first `cpu-expert-m5` /
  `cpu-expert-n100` were trained with), seeds 0, 1, 2;
- macopo at k2 = 20 (k1 = M-1), guided by that setting's shipped expert: the scale
  study's pairs (`benchmarks/scale_study.sh pairs`: the cpu preset, 400 / 200
  iterations), seeds 1, 2, 3. The runs in results/baselines at N = 100, M = 10 were
  guided by the `cpu-expert-n100` trained with the recipe above (shipped until
  2026-12-25; `git log jaxvrp/policies/cpu-expert-n100` has it); a rerun now takes
  the fine-tuned one that replaced it.

Every run trains into `--runs` (kill-safe: a rerun resumes the runs not finished and
skips those done), then its final policy is evaluated greedily on the 200 fixed
instances of the rolling-horizon sweeps (seed 12345; FO for the expert, k2 = 20 for
MACOPO); results after every run in `--out`: baselines.json, baselines.md (each arm
against the critic, paired per seed and pooled; and against the rolling horizon at
0.02 s at the run's view: full for the expert, k2 = 20 for MACOPO) and
curves_{stage}_N{N}_M{M}.png (the training batch's reward against wall minutes, every
seed).

    python benchmarks/baselines.py --settings 50:5 --stages expert --seeds 0 \\
        --arms critic shared-k8     # one pair, about 80 minutes on the 2-core host
    python benchmarks/baselines.py --settings 100:10 --stages expert --seeds 1 \
        --arms critic &             # N = 100, M = 10: about an hour a run, with
    python benchmarks/baselines.py --settings 100:10 --stages expert --seeds 1 \
        --arms shared-k8            # the other arm beside it (results merge)
    python benchmarks/baselines.py  # the whole A/B (about 16 hours here)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (
    ROLLING_SWEEPS,
    greedy_rewards,
    machine_info,
    matmul_peak,
    paired,
    rolling_rewards,
    stamp,
)

from jaxvrp import VRPTW, EnvConfig, parallel
from jaxvrp.eval import fixed_instances, load_for
from jaxvrp.train import TrainConfig, make_train, read_metrics
from jaxvrp.train.checkpoint import read_config, run_path

ROOT = Path(__file__).resolve().parent
ARMS = {
    "critic": {},
    "shared-k8": {"baseline": "shared", "rollouts_per_instance": 8, "augment": True},
    "both-k8": {"baseline": "both", "rollouts_per_instance": 8, "augment": True},
    "shared-k4": {"baseline": "shared", "rollouts_per_instance": 4, "augment": True},
}
GUIDE = {(50, 5): "cpu-expert-m5", (100, 10): "cpu-expert-n100"}  # MACOPO's expert
MACOPO_ITERATIONS = {(50, 5): 400, (100, 10): 200}
SEEDS = {"expert": [0, 1, 2], "macopo": [1, 2, 3]}
K2_PO = 20


def recipe(stage: str, n: int, m: int, seed: int, arm: str, scale: float) -> TrainConfig:
    if stage == "expert":
        base = TrainConfig.preset(
            "cpu", "expert", env=EnvConfig().at_size(n, m), lr_schedule="cosine",
            num_devices=2,
        )  # fmt: skip
    else:
        base = TrainConfig.preset(
            "cpu", "macopo", env=EnvConfig().at_size(n, m), k1_range=(m - 1, m - 1),
            k2_range=(K2_PO, K2_PO), iterations=MACOPO_ITERATIONS[(n, m)],
            lr_schedule="cosine", num_devices=2,
        )  # fmt: skip
    iterations = max(base.chunk_iterations, round(base.iterations * scale))
    return dataclasses.replace(base, seed=seed, iterations=iterations, **ARMS[arm])


def evaluate(run_dir: Path, stage: str, n: int, m: int, num: int) -> np.ndarray:
    """Greedy rewards [num] of the run's final policy on the fixed instances."""
    config = EnvConfig().at_size(n, m)
    loaded = load_for(str(run_dir), config)
    view, k2 = ("fo", n) if stage == "expert" else ("po", K2_PO)
    instances = fixed_instances(config, num, 12345)
    return greedy_rewards(VRPTW(config), loaded.model, loaded.params, instances, view, k2)


def curve(run_dir: Path) -> tuple[list[float], list[float]]:
    """(wall minutes of training, batch reward) per iteration (compile time left out)."""
    rows, batch = read_metrics(run_dir), read_config(run_dir).batch_size
    seconds = np.cumsum([batch / r["chunk_instances_per_s"] for r in rows])
    return [float(s) / 60 for s in seconds], [r["reward"] for r in rows]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--settings", nargs="+", default=["50:5", "100:10"])
    p.add_argument(
        "--stages", nargs="+", default=["expert", "macopo"], choices=["expert", "macopo"]
    )
    p.add_argument("--arms", nargs="+", default=["critic", "shared-k8"], choices=list(ARMS))
    p.add_argument("--seeds", nargs="*", type=int, help="default: 0 1 2 (expert), 1 2 3 (macopo)")
    p.add_argument("--scale", type=float, default=1.0, help="iterations x this (a shorter A/B)")
    p.add_argument("--instances", type=int, default=200)
    p.add_argument("--runs", type=Path, default=Path("runs/baselines"))
    p.add_argument("--out", type=Path, default=ROOT / "results/baselines")
    args = p.parse_args(argv)
    parallel.split_cpu_devices(2)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "baselines.json"
    results = json.loads(path.read_text()) if path.exists() else {"runs": []}
    results.update(machine=machine_info(), anchor_matmul_gflops=matmul_peak(1024))
    done = {r["name"] for r in results["runs"]}
    for text in args.settings:
        n, m = (int(x) for x in text.split(":"))
        for stage in args.stages:
            for seed in args.seeds if args.seeds is not None else SEEDS[stage]:
                for arm in args.arms:
                    name = f"{stage}-n{n}-m{m}-{arm}-s{seed}"
                    if args.scale != 1.0:
                        name += f"-x{args.scale:g}"
                    if name in done:
                        continue
                    config = recipe(stage, n, m, seed, arm, args.scale)
                    expert = run_path(GUIDE[(n, m)]) if stage == "macopo" else None
                    out = args.runs / name
                    print(f"=== {name}: {config.iterations} iterations", flush=True)
                    t0 = time.perf_counter()
                    make_train(config, expert).run(out, resume=(out / "config.json").exists())
                    total_s = time.perf_counter() - t0
                    rewards = evaluate(out, stage, n, m, args.instances)
                    minutes, batch_reward = curve(out)
                    if path.exists():  # another invocation may have added runs meanwhile
                        results["runs"] = json.loads(path.read_text())["runs"]
                    results["runs"].append({
                        "name": name, "stage": stage, "N": n, "M": m, "arm": arm, "seed": seed,
                        "scale": args.scale, "iterations": config.iterations,
                        "train_minutes": minutes[-1], "invocation_s": total_s,
                        "mean": float(rewards.mean()), "rewards": rewards.tolist(),
                        "curve": {"minutes": minutes, "reward": batch_reward},
                        "stamp": stamp(), "anchor_matmul_gflops": results["anchor_matmul_gflops"],
                    })  # fmt: skip
                    path.write_text(json.dumps(results, indent=1))
                    write_outputs(results, args.out)
                    print(f"    {name}: greedy {rewards.mean():.2f} after {minutes[-1]:.1f} "
                          "training minutes", flush=True)  # fmt: skip
    write_outputs(results, args.out)
    return 0


def write_outputs(results: dict, out: Path) -> None:
    runs = results["runs"]
    lines = [
        f"Measured on {results['machine'].get('cpu', '?')}; wall minutes of training (compile "
        f"time apart); greedy rewards on the first {len(runs[0]['rewards']) if runs else 0} "
        "fixed instances (seed 12345); paired 95% "
        "intervals. `- critic`: the arm minus the critic run of the same seed (pooled: "
        "every instance of every seed).",
        "",
        "| stage | N | M | arm | seeds | iterations | train min | reward | - critic "
        "| - RH 0.02 s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups: dict[tuple, list[dict]] = {}
    for r in runs:
        groups.setdefault((r["stage"], r["N"], r["M"], r["scale"], r["arm"]), []).append(r)
    for (stage, n, m, scale, arm), rs in sorted(groups.items()):
        rewards = np.concatenate([r["rewards"] for r in rs])
        mean, ci = float(rewards.mean()), float(1.96 * rewards.std(ddof=1) / np.sqrt(len(rewards)))
        critic = {r["seed"]: r for r in groups.get((stage, n, m, scale, "critic"), [])}
        pairs = [(r["rewards"], critic[r["seed"]]["rewards"]) for r in rs if r["seed"] in critic]
        vs = ""
        if arm != "critic" and pairs:
            d = paired(np.concatenate([a for a, _ in pairs]), np.concatenate([b for _, b in pairs]))
            vs = f"{d[0]:+.2f} +- {d[1]:.2f}"
        rh = ""
        if m in ROLLING_SWEEPS:  # the re-planner at the run's own view: full, or k2 = 20
            ref = rolling_rewards(n, m, n if stage == "expert" else K2_PO)
            d = paired(rewards, np.tile(ref[: len(rs[0]["rewards"])], len(rs)))
            rh = f"{d[0]:+.2f} +- {d[1]:.2f}"
        minutes = np.mean([r["train_minutes"] for r in rs])
        seeds = ",".join(str(r["seed"]) for r in rs)
        lines.append(f"| {stage} | {n} | {m} | {arm} | {seeds} | {rs[0]['iterations']} | "
                     f"{minutes:.1f} | {mean:.2f} +- {ci:.2f} | {vs} | {rh} |")  # fmt: skip
    (out / "baselines.md").write_text("\n".join(lines) + "\n")
    plot_curves(groups, out)


def plot_curves(groups: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figures: dict[tuple, list] = {}
    for (stage, n, m, scale, arm), rs in groups.items():
        figures.setdefault((stage, n, m, scale), []).append((arm, rs))
    for (stage, n, m, scale), arms in figures.items():
        fig, ax = plt.subplots(figsize=(6.4, 4))
        for i, (arm, rs) in enumerate(sorted(arms)):
            for j, r in enumerate(rs):
                x, y = np.asarray(r["curve"]["minutes"]), np.asarray(r["curve"]["reward"])
                w = max(1, len(y) // 40)  # a moving mean over ~2.5% of the run
                smooth = np.convolve(y, np.ones(w) / w, mode="valid")
                ax.plot(x[w - 1 :], smooth, color=f"C{i}", lw=1, label=arm if j == 0 else None)
        ax.set(xlabel="training wall minutes (compile apart)", ylabel="batch reward (sampled)",
               title=f"{stage}, N = {n}, M = {m}: baselines")  # fmt: skip
        ax.legend()
        suffix = "" if scale == 1.0 else f"_x{scale:g}"
        fig.savefig(out / f"curves_{stage}_N{n}_M{m}{suffix}.png", dpi=120, bbox_inches="tight")
        plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
