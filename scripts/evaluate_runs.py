"""Greedy evaluation of trained runs and of the heuristics on one fixed set of instances
(95% confidence intervals): the learning result of a training run.

Each run is evaluated with the view it was trained for (its largest k); the heuristics
with the full view and with every k2 of the runs. Two runs evaluated with the same view
are also compared per instance (paired): the mean of their difference with its 95%
confidence interval.

    python scripts/evaluate_runs.py RUN_DIR [RUN_DIR ...] [--instances 1000] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np
from tqdm.auto import tqdm

from jaxvrp import VRPTW, EnvConfig, ModelPolicy, heuristic_policies
from jaxvrp import rollout as shared_rollout
from jaxvrp.eval.stats import mean_ci
from jaxvrp.train import load_run
from jaxvrp.train.checkpoint import read_config


def evaluate(env: VRPTW, policy, instances, k1: int, k2: int, carry_fn=None) -> np.ndarray:
    """Total reward [I] of `policy` on `instances` [I] with view (k1, k2), one jitted
    rollout over the whole set."""

    def run(instances):
        states, timesteps = jax.vmap(env.init, in_axes=(0, None, None))(instances, k1, k2)
        carry = None if carry_fn is None else carry_fn(states)
        final, _, _ = shared_rollout(env, policy, jax.random.key(0), states, timesteps, carry)
        return final.total_reward

    return np.asarray(jax.jit(run)(instances))


def evaluate_runs(runs: list[tuple[str, Path]], num_instances: int, seed: int = 12345):
    """Rows {policy, view, mean, ci95} for the named runs and the heuristics, on
    `num_instances` instances of the runs' generator drawn from `seed`."""
    configs = [read_config(d) for _, d in runs]
    distribution = lambda c: {**c.env.__dict__, "max_k1": None, "max_k2": None}  # noqa: E731
    for (_, d), c in zip(runs, configs, strict=True):
        if distribution(c) != distribution(configs[0]):
            raise ValueError(f"{d} was trained on other instances than {runs[0][1]}")
    env_cfg = EnvConfig(**distribution(configs[0]))
    n, m = env_cfg.num_customers, env_cfg.num_vehicles
    keys = jax.random.split(jax.random.key(seed), num_instances)
    instances = jax.jit(jax.vmap(VRPTW(env_cfg).generate))(keys)
    jobs, views = [], {n}
    for label, run_dir in runs:
        run = load_run(run_dir)
        cfg = run.env_config
        policy = ModelPolicy(run.model, run.params, greedy=True, record_logits=False)
        k1, k2 = cfg.K1, cfg.K2
        views.add(k2)
        jobs.append((label, VRPTW(cfg), policy, k1, k2, policy.init_carry))
    for k2 in sorted(views, reverse=True):
        env = VRPTW(EnvConfig(**{**env_cfg.__dict__, "max_k2": k2}))
        jobs += [
            (name, env, p, m - 1, k2, None) for name, p in heuristic_policies(env.config).items()
        ]
    rows, runs_by_view = [], {}
    for i, (label, env, policy, k1, k2, carry_fn) in enumerate(
        tqdm(jobs, desc="evaluate", unit="policy")
    ):
        rewards = evaluate(env, policy, instances, k1, k2, carry_fn)
        mean, half = mean_ci(rewards)
        view = f"k=({k1}, {k2})"
        rows.append({"policy": label, "view": view, "mean": mean, "ci95": half})
        if i < len(runs):
            runs_by_view.setdefault(view, []).append((label, rewards))
    for view, evaluated in runs_by_view.items():
        for j, (a, ra) in enumerate(evaluated):
            for b, rb in evaluated[j + 1 :]:
                mean, half = mean_ci(ra - rb)
                label = f"{a} - {b} (paired)"
                rows.append({"policy": label, "view": view, "mean": mean, "ci95": half})
    return rows


def markdown(rows) -> str:
    lines = ["| policy | view (k1, k2) | mean total reward | 95% CI |", "|---|---|---|---|"]
    lines += [
        f"| {r['policy']} | {r['view']} | {r['mean']:.2f} | +-{r['ci95']:.2f} |" for r in rows
    ]
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--instances", type=int, default=1000)
    p.add_argument("--seed", type=int, default=12345, help="of the fixed instance set")
    p.add_argument("--out", type=Path, help="write the rows as JSON here (and .md beside)")
    args = p.parse_args()
    runs = [(f"{read_config(d).stage} ({d.name})", d) for d in args.runs]
    rows = evaluate_runs(runs, args.instances, args.seed)
    text = markdown(rows)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(
            json.dumps({"instances": args.instances, "seed": args.seed, "rows": rows}, indent=2)
        )
        args.out.with_suffix(".md").write_text(
            f"Greedy decoding, {args.instances} instances (seed {args.seed}).\n\n{text}\n"
        )


if __name__ == "__main__":
    sys.exit(main())
