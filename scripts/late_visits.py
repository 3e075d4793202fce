"""Where a trained policy loses reward: its greedy decisions on fixed instances, binned
by the slack of the chosen customer at the mean speed (due - now - distance / V), with
the share of each bin that ended LATE, and the customers that EXPIRED unvisited.

A decision with negative slack is expected to be late even before the travel noise; a
policy takes it when the customer would expire anyway (LATE and EXPIRED both cost
c_pen), so those late visits are customers lost earlier, by the sequence of visits,
not by the last decision's risk.

    python scripts/late_visits.py RUN_DIR [--instances 1000] [--seed 12345]
"""

from __future__ import annotations

import argparse
import itertools

import jax
import numpy as np

from jaxvrp import VRPTW, ModelPolicy, rollout
from jaxvrp.env.constants import EXPIRED, LATE
from jaxvrp.train import load_run

BINS = (-np.inf, 0.0, 5.0, 10.0, 20.0, 40.0, np.inf)


def decisions(run_dir: str, num_instances: int, seed: int):
    """(slack [I, T], chosen [I, T], late [I, T], expired [I]) of the run's greedy policy
    with the largest view it was trained for (k1 = K1, k2 = K2). `run_dir` is a run
    directory or the name of a shipped policy."""
    run = load_run(run_dir)
    cfg, env = run.env_config, VRPTW(run.env_config)
    policy = ModelPolicy(run.model, run.params, greedy=True, record_logits=False)
    keys = jax.random.split(jax.random.key(seed), num_instances)
    instances = jax.jit(jax.vmap(env.generate))(keys)

    def run(instances):
        states, ts = jax.vmap(env.init, in_axes=(0, None, None))(instances, cfg.K1, cfg.K2)
        carry = policy.init_carry(states)
        final, _, traj = rollout(
            env, policy, jax.random.key(0), states, ts, carry, record_observations=True
        )
        return final.status, traj.action, traj.valid, traj.observation, traj.info["slot"]

    status, action, valid, obs, slot = jax.device_get(jax.jit(run)(instances))
    chosen = valid & (action > 0)
    # The chosen slot's features: (dx, dy, dist, ready - t, due - t, ...) (Observation).
    feats = np.take_along_axis(
        obs.customer_features, np.maximum(slot - 1, 0)[..., None, None], axis=2
    )[:, :, 0]
    slack = feats[..., 4] - feats[..., 2] / cfg.mean_speed
    # Each customer is visited at most once, so its final status is its visit's outcome.
    outcome = np.take_along_axis(status, np.maximum(action - 1, 0), axis=1)
    late = chosen & (outcome == LATE)
    expired = (status == EXPIRED).sum(axis=1)
    return slack, chosen, late, expired


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir")
    p.add_argument("--instances", type=int, default=1000)
    p.add_argument("--seed", type=int, default=12345)
    args = p.parse_args()
    slack, chosen, late, expired = decisions(args.run_dir, args.instances, args.seed)
    n = args.instances
    print(f"{args.run_dir}, greedy, {n} instances (seed {args.seed}):")
    print(f"late visits {late.sum() / n:.3f} per instance, expired {expired.mean():.3f}\n")
    print("| slack at the mean speed (min) | decisions / instance | late share | late / instance |")
    print("|---|---|---|---|")
    for lo, hi in itertools.pairwise(BINS):
        m = chosen & (slack >= lo) & (slack < hi)
        share = (late & m).sum() / max(m.sum(), 1)
        per = (late & m).sum() / n
        print(f"| [{lo:g}, {hi:g}) | {m.sum() / n:.3f} | {share:.3f} | {per:.3f} |")


if __name__ == "__main__":
    main()
