"""Quickstart: train a small FO expert, then a MACOPO PO policy that sees its 20 nearest
customers, and compare them with the hand-written heuristics on the same fixed
instances (greedy decoding, 95% confidence intervals). Writes the runs, a results table
and the training plots under --out (default `quickstart/`). About 5 to 10 minutes on a
2-core CPU; rerunning it continues (or reuses) the runs already there.

    python scripts/quickstart.py [--out DIR] [--expert-iterations N] [--po-iterations N]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import jax
import numpy as np
from tqdm.auto import tqdm

from jaxvrp import (
    VRPTW,
    EnvConfig,
    ModelPolicy,
    PolicyModel,
    TrainConfig,
    heuristic_policies,
    load_policy,
    make_train,
    rollout,
)
from jaxvrp.cli import enable_compilation_cache
from jaxvrp.train.checkpoint import read_config
from jaxvrp.train.plots import plot_runs

PO_K2 = 20


def evaluate(env: VRPTW, policy, instances, k1: int, k2: int, carry_fn=None) -> np.ndarray:
    """Total reward [num_instances] of `policy` on `instances` [I] with view (k1, k2),
    one jitted rollout over the whole set."""

    def run(instances):
        states, timesteps = jax.vmap(env.init, in_axes=(0, None, None))(instances, k1, k2)
        carry = None if carry_fn is None else carry_fn(states)
        final, _, _ = rollout(env, policy, jax.random.key(0), states, timesteps, carry)
        return final.total_reward

    return np.asarray(jax.jit(run)(instances))


def mean_ci(x: np.ndarray) -> tuple[float, float]:
    """Mean and the half-width of its 95% confidence interval (normal approximation)."""
    return float(np.mean(x)), float(1.96 * np.std(x, ddof=1) / math.sqrt(len(x)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("quickstart"))
    parser.add_argument("--expert-iterations", type=int, default=200)
    parser.add_argument("--po-iterations", type=int, default=150)
    parser.add_argument("--instances", type=int, default=1000, help="fixed evaluation set")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    enable_compilation_cache()
    t_start = time.perf_counter()
    out = args.out
    expert_dir, po_dir = out / "expert", out / "macopo-k2-20"

    print(f"[1/3] FO expert: {args.expert_iterations} iterations (cpu preset)", flush=True)
    expert_cfg = TrainConfig.preset(
        "cpu", "expert", iterations=args.expert_iterations, seed=args.seed
    )
    make_train(expert_cfg).run(expert_dir, resume=True)

    print(f"[2/3] MACOPO PO policy, k2 = {PO_K2}: {args.po_iterations} iterations", flush=True)
    po_cfg = TrainConfig.preset(
        "cpu",
        "macopo",
        iterations=args.po_iterations,
        k2_range=(PO_K2, PO_K2),
        seed=args.seed + 1,
    )
    make_train(po_cfg, expert_dir).run(po_dir, resume=True)

    print(f"[3/3] greedy evaluation on {args.instances} fixed instances", flush=True)
    env_cfg = EnvConfig()
    n, m = env_cfg.num_customers, env_cfg.num_vehicles
    keys = jax.random.split(jax.random.key(12345), args.instances)
    instances = jax.jit(jax.vmap(VRPTW(env_cfg).generate))(keys)
    rows = []

    def add(name, view, rewards):
        mean, half = mean_ci(rewards)
        rows.append({"policy": name, "view": view, "mean": mean, "ci95": half})

    jobs = []
    for label, run_dir, k2 in [("FO expert", expert_dir, n), ("MACOPO PO policy", po_dir, PO_K2)]:
        cfg, params, _ = load_policy(run_dir)
        model = PolicyModel.create(read_config(run_dir).model, cfg)
        policy = ModelPolicy(model, params, greedy=True, record_logits=False)
        jobs.append((label, VRPTW(cfg), policy, k2, policy.init_carry))
    for k2 in (n, PO_K2):
        env = VRPTW(EnvConfig(max_k2=k2))
        jobs += [(name, env, p, k2, None) for name, p in heuristic_policies(env.config).items()]
    for label, env, policy, k2, carry_fn in tqdm(jobs, desc="evaluate", unit="policy"):
        add(label, f"k=({m - 1}, {k2})", evaluate(env, policy, instances, m - 1, k2, carry_fn))

    table = ["| policy | view (k1, k2) | mean total reward | 95% CI |", "|---|---|---|---|"]
    table += [
        f"| {r['policy']} | {r['view']} | {r['mean']:.2f} | +-{r['ci95']:.2f} |" for r in rows
    ]
    text = "\n".join(table)
    plots = plot_runs([expert_dir, po_dir], out)
    elapsed = time.perf_counter() - t_start
    (out / "results.md").write_text(
        f"Greedy decoding, {args.instances} instances (N={n}, M={m}), seed {args.seed}.\n\n"
        f"{text}\n\nTotal time {elapsed / 60:.1f} min.\n"
    )
    (out / "results.json").write_text(json.dumps({"rows": rows, "seconds": elapsed}, indent=2))
    print()
    print(text)
    print(f"\nruns: {expert_dir}, {po_dir}")
    print(f"results: {out / 'results.md'}; plots: {', '.join(str(p) for p in plots)}")
    print(f"total time: {elapsed / 60:.1f} min")


if __name__ == "__main__":
    sys.exit(main())
