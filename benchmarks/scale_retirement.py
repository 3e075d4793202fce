"""How vehicles end their day, per policy and size: the diagnosis of the scale-up
(benchmarks/RESULTS.md, "The scale-up").

In a static instance a vehicle that picks the depot while at the depot is done for the
day (SPEC section 2). For each size and method this plays the same fixed instances
(`fixed_instances`, seed 12345, greedy) and reports the mean reward, the share of
vehicles that serve nobody, the depot picks per vehicle, when each vehicle first picks
the depot (median over vehicles that do), and the customers served per vehicle
(10th / 50th / 90th percentiles).

    python benchmarks/scale_retirement.py RUN --sizes 100:20 500:100 [--instances 24]
        [--view 9:20] [--out benchmarks/results/scale/retirement]

Writes retirement.json and retirement.md in --out and prints the table; states the
host and thread setup beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np

from jaxvrp import VRPTW, EnvConfig
from jaxvrp.env.heuristics import make_earliest_due_feasible
from jaxvrp.env.rollout import rollout
from jaxvrp.eval import fixed_instances, load_for
from jaxvrp.policy.model import ModelPolicy


def day_ends(trajectory, num_vehicles: int) -> dict:
    """Per-vehicle counts from a trajectory [B, T]: served visits (positive reward),
    depot picks, and the time of each vehicle's first depot pick (NaN if none)."""
    action, vehicle = np.asarray(trajectory.action), np.asarray(trajectory.vehicle)
    valid, reward = np.asarray(trajectory.valid), np.asarray(trajectory.reward)
    clock = np.asarray(trajectory.time)
    batch = action.shape[0]
    served = np.zeros((batch, num_vehicles))
    depot = np.zeros((batch, num_vehicles))
    first = np.full((batch, num_vehicles), np.nan)
    for b in range(batch):
        for t in np.nonzero(valid[b])[0]:
            v = vehicle[b, t]
            if action[b, t] == 0:
                depot[b, v] += 1
                if np.isnan(first[b, v]):
                    first[b, v] = clock[b, t]
            elif reward[b, t] > 0:
                served[b, v] += 1
    p10, p50, p90 = np.percentile(served, [10, 50, 90])
    return {
        "reward": float(np.sum(reward * valid, axis=1).mean()),
        "idle_vehicles": float(np.mean(served == 0)),
        "depot_picks_per_vehicle": float(depot.mean()),
        "first_depot_pick_median": float(np.nanmedian(first)) if np.any(~np.isnan(first)) else None,
        "served_per_vehicle_p10_p50_p90": [float(p10), float(p50), float(p90)],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", help="PO run directory or shipped name")
    parser.add_argument("--sizes", nargs="+", default=["100:20", "500:100"], help="N:M")
    parser.add_argument("--instances", type=int, default=24)
    parser.add_argument("--view", default="9:20", help="K1:K2 (clipped to M-1, N)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/scale/retirement"))
    args = parser.parse_args()
    k1_req, k2_req = (int(x) for x in args.view.split(":"))
    results = []
    for size in args.sizes:
        n, m = (int(x) for x in size.split(":"))
        config = EnvConfig(num_customers=n, num_vehicles=m)
        env = VRPTW(config)
        instances = fixed_instances(config, args.instances, seed=12345)
        k1, k2 = min(k1_req, m - 1), min(k2_req, n)
        loaded = load_for(args.run, config)
        methods = {
            "policy": ModelPolicy(loaded.model, loaded.params, greedy=True),
            "earliest_due_feasible": make_earliest_due_feasible(config),
        }
        start = jax.jit(jax.vmap(lambda i, k1=k1, k2=k2, env=env: env.init(i, k1, k2)))
        for name, policy in methods.items():
            state, timestep = start(instances)
            carry = policy.init_carry(state) if isinstance(policy, ModelPolicy) else None
            play = jax.jit(
                lambda s, t, c, env=env, p=policy: rollout(env, p, jax.random.key(0), s, t, c)
            )
            tic = time.perf_counter()
            trajectory = jax.block_until_ready(play(state, timestep, carry)[2])
            row = {"N": n, "M": m, "k1": k1, "k2": k2, "method": name, **day_ends(trajectory, m)}
            row["seconds_with_compile"] = time.perf_counter() - tic
            results.append(row)
            print(json.dumps(row), flush=True)
    setup = (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"jax {jax.__version__} on {jax.default_backend()} ({jax.device_count()} device(s)), "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}"
    )
    lines = [
        f"run {args.run}, {args.instances} instances per size (seed 12345), greedy; {setup}",
        "",
        "| N | M | view | method | reward | vehicles serving nobody | depot picks / vehicle "
        "| first depot pick (median t) | served / vehicle p10 / p50 / p90 |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        first = (
            "-" if r["first_depot_pick_median"] is None else f"{r['first_depot_pick_median']:.0f}"
        )
        p = "/".join(f"{x:.0f}" for x in r["served_per_vehicle_p10_p50_p90"])
        lines.append(
            f"| {r['N']} | {r['M']} | ({r['k1']}, {r['k2']}) | {r['method']} | {r['reward']:.2f} "
            f"| {r['idle_vehicles']:.1%} | {r['depot_picks_per_vehicle']:.2f} | {first} | {p} |"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "retirement.json").write_text(
        json.dumps({"run": args.run, "setup": setup, "rows": results}, indent=1)
    )
    (args.out / "retirement.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
