"""How vehicles end their day, per policy, size and depot guard: the diagnosis of the
scale-up and the re-scoring of the shipped policies with the guard
(`ModelConfig.depot_guard`; benchmarks/RESULTS.md, "The scale-up").

In a static instance a vehicle that picks the depot while at the depot is done for the day
(the environment page of the docs). For each size N:M and each run (a run directory or
shipped name) this plays the same fixed instances (`fixed_instances`, seed 12345, greedy)
with the guard off and on (`--guard`), PO runs at `--view` and experts with the full view,
and the earliest-due rule with the same view. Per row: the mean reward with its 95%
confidence interval, the paired difference from the rule (per instance, with its CI), the
share of vehicles that serve nobody, the share of depot-at-the-depot picks made while a
customer in view could still be reached in time at the mean speed (what the guard
refuses), the depot picks per vehicle, when each vehicle first picks the depot (median
over vehicles that do), and the customers served per vehicle (10th / 50th / 90th
percentiles).

    python benchmarks/scale_retirement.py cpu-mixed-macopo-k2 cpu-mixed-expert \\
        --sizes 50:10 100:20 200:40 500:100 1000:200 [--instances 100] [--view 9:20] \\
        [--guard both] [--out benchmarks/results/scale/retirement]

Writes retirement.json and retirement.md in --out and prints the table; states the
host and thread setup beside it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, markdown_table, write_results

from jaxvrp import VRPTW, EnvConfig
from jaxvrp.env.heuristics import make_earliest_due_feasible
from jaxvrp.env.rollout import rollout
from jaxvrp.eval import fixed_instances, load_for
from jaxvrp.eval.stats import mean_ci
from jaxvrp.policy.masks import idle_refused
from jaxvrp.policy.model import ModelPolicy

RULE = "earliest due"


@dataclasses.dataclass(frozen=True)
class Watched:
    """A rollout policy that records, per decision, whether it picked the depot while at
    the depot with a customer in its view reachable in time (`idle_refused` of the view
    it decided on: the acting vehicle's, or the FO view for an expert)."""

    policy: object
    env: VRPTW
    full_view: bool

    def init_carry(self, state):
        init = getattr(self.policy, "init_carry", None)
        return None if init is None else init(state)

    def __call__(self, key, state, timestep, carry):
        node, info, carry = self.policy(key, state, timestep, carry)
        obs = self.env.observe_nodes(state) if self.full_view else timestep.observation
        work = idle_refused(obs, self.env.config.mean_speed)
        return node, {"idle_in_sight": (node == 0) & work}, carry


def day_ends(trajectory, num_vehicles: int) -> dict:
    """Per-episode rewards and per-vehicle counts from a trajectory [B, T]: served
    visits (positive reward), depot picks, the time of each vehicle's first depot pick
    (NaN if none), and the depot-at-the-depot picks with work in sight."""
    action, vehicle = np.asarray(trajectory.action), np.asarray(trajectory.vehicle)
    valid, reward = np.asarray(trajectory.valid), np.asarray(trajectory.reward)
    clock = np.asarray(trajectory.time)
    idle = np.asarray(trajectory.info["idle_in_sight"]) & valid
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
    depot_picks = max(float(depot.sum()), 1.0)
    return {
        "rewards": np.sum(reward * valid, axis=1),
        "idle_vehicles": float(np.mean(served == 0)),
        "idle_picks_in_sight": float(idle.sum() / depot_picks),
        "depot_picks_per_vehicle": float(depot.mean()),
        "first_depot_pick_median": float(np.nanmedian(first)) if np.any(~np.isnan(first)) else None,
        "served_per_vehicle_p10_p50_p90": [float(p10), float(p50), float(p90)],
    }


def play(env, policy, instances, k1, k2, full_view):
    """The greedy trajectory of `policy` on `instances` with the view (k1, k2)."""
    watched = Watched(policy, env, full_view)
    k1 = jnp.full(instances.depot_xy.shape[:1], k1, jnp.int32)
    k2 = jnp.full(instances.depot_xy.shape[:1], k2, jnp.int32)

    def run(instances, k1, k2):
        state, timestep = jax.vmap(env.init)(instances, k1, k2)
        return rollout(env, watched, jax.random.key(0), state, timestep, watched.init_carry(state))

    return jax.jit(run)(instances, k1, k2)[2]


def with_guard(loaded, guard: bool):
    """The loaded policy with its depot guard on or off."""
    config = dataclasses.replace(loaded.model.model_config, depot_guard=guard)
    return dataclasses.replace(loaded, model=dataclasses.replace(loaded.model, model_config=config))


def measure(runs, sizes, instances_per_size, view, guards) -> list[dict]:
    rows = []
    for n, m in sizes:
        config = EnvConfig(num_customers=n, num_vehicles=m)
        instances = fixed_instances(config, instances_per_size, seed=12345)
        po_view = (min(view[0], m - 1), min(view[1], n))
        # The PO plays observe into buffers of the view's size (a decision over its own
        # slots); the full view into the whole buffers.
        envs = {"po": VRPTW(dataclasses.replace(config, max_k1=po_view[0], max_k2=po_view[1]))}
        envs["full"] = VRPTW(config)
        rule = make_earliest_due_feasible(config)
        rule_rewards = {}
        for label, (k1, k2) in (("po", po_view), ("full", (m - 1, n))):
            tic = time.perf_counter()
            traj = play(envs[label], rule, instances, k1, k2, False)
            row = {"N": n, "M": m, "k1": k1, "k2": k2, "method": RULE, "guard": "-"}
            row |= day_ends(traj, m)
            row["seconds_with_compile"] = time.perf_counter() - tic
            rule_rewards[label] = row["rewards"]
            rows.append(row)
        for run in runs:
            loaded = load_for(run, config)
            full = loaded.stage == "expert"
            k1, k2 = (m - 1, n) if full else po_view
            for guard in guards:
                policy = ModelPolicy(
                    with_guard(loaded, guard).model,
                    loaded.params,
                    view="fo" if full else "po",
                    greedy=True,
                    record_logits=False,
                )
                tic = time.perf_counter()
                traj = play(envs["full" if full else "po"], policy, instances, k1, k2, full)
                row = {"N": n, "M": m, "k1": k1, "k2": k2, "method": run, "guard": guard}
                row |= day_ends(traj, m)
                row["seconds_with_compile"] = time.perf_counter() - tic
                diff = row["rewards"] - rule_rewards["full" if full else "po"]
                row["vs_rule"] = mean_ci(diff)
                rows.append(row)
                print(json.dumps(summary(row)), flush=True)
    return rows


def summary(row: dict) -> dict:
    """The row with its per-instance rewards as a mean and CI (what the JSON keeps)."""
    out = {k: v for k, v in row.items() if k != "rewards"}
    out["reward"] = mean_ci(row["rewards"])
    return out


def table(rows: list[dict]) -> str:
    headers = ["N", "M", "view", "method", "guard", "reward", "vs earliest due (paired)",
               "vehicles serving nobody", "depot-at-depot picks with work in sight",
               "depot picks / vehicle", "first depot pick (median t)",
               "served / vehicle p10 / p50 / p90"]  # fmt: skip
    lines = []
    for r in map(summary, rows):
        first = r["first_depot_pick_median"]
        vs = r.get("vs_rule")
        lines.append([
            r["N"], r["M"], f"({r['k1']}, {r['k2']})", r["method"], str(r["guard"]),
            f"{r['reward'][0]:.2f} +- {r['reward'][1]:.2f}",
            "-" if vs is None else f"{vs[0]:+.2f} +- {vs[1]:.2f}",
            f"{r['idle_vehicles']:.1%}", f"{r['idle_picks_in_sight']:.1%}",
            f"{r['depot_picks_per_vehicle']:.2f}", "-" if first is None else f"{first:.0f}",
            "/".join(f"{x:.0f}" for x in r["served_per_vehicle_p10_p50_p90"]),
        ])  # fmt: skip
    return markdown_table(headers, lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", help="run directories or shipped names")
    parser.add_argument("--sizes", nargs="+", default=["100:20", "500:100"], help="N:M")
    parser.add_argument("--instances", type=int, default=100)
    parser.add_argument("--view", default="9:20", help="K1:K2 of PO runs (clipped to M-1, N)")
    parser.add_argument("--guard", choices=["both", "on", "off"], default="both")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/scale/retirement"))
    args = parser.parse_args()
    view = tuple(int(x) for x in args.view.split(":"))
    sizes = [tuple(int(x) for x in s.split(":")) for s in args.sizes]
    guards = {"both": [False, True], "on": [True], "off": [False]}[args.guard]
    rows = measure(args.runs, sizes, args.instances, view, guards)
    machine = machine_info()
    text = (
        f"{args.instances} instances per size (seed 12345), greedy; PO runs at view "
        f"{args.view} (clipped), experts with the full view, each against the earliest-due "
        f"rule with the same view. {machine['cpu']} ({machine['cpu_count']} cores), jax "
        f"{machine['jax']} on {machine['backend']}, one device on both threads.\n\n" + table(rows)
    )
    payload = {"runs": args.runs, "machine": machine, "rows": [summary(r) for r in rows]}
    path = write_results("retirement", payload, text, args.out)
    print(text)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
