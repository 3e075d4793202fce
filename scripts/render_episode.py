"""Render one episode of a heuristic policy to a PNG (route map and vehicle timeline).

    PYTHONPATH=. python scripts/render_episode.py --policy earliest_due_feasible \
        --dynamic-ratio 0.3 --out episode.png

Needs matplotlib (`pip install jaxvrp[plot]`).
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.constants import LATE, SERVED
from jaxvrp.env.dynamics import VRPTW
from jaxvrp.env.heuristics import heuristic_policies
from jaxvrp.env.rollout import batch_reset, rollout
from jaxvrp.env.viewer import save_episode_png, take_instance

POLICIES = ("random", "nearest_feasible", "earliest_due_feasible")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--customers", type=int, default=50, help="N (default 50)")
    p.add_argument("--vehicles", type=int, default=10, help="M (default 10)")
    p.add_argument("--policy", choices=POLICIES, default="earliest_due_feasible")
    p.add_argument("--dynamic-ratio", type=float, default=0.0, help="share of dynamic requests")
    p.add_argument("--k1", type=int, default=None, help="observed vehicles (default M-1 = 9)")
    p.add_argument("--k2", type=int, default=None, help="observed customers (default N = 50)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of instance and policy")
    p.add_argument("--out", default="episode.png", help="PNG path (default episode.png)")
    return p.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    config = EnvConfig(
        num_customers=args.customers,
        num_vehicles=args.vehicles,
        dynamic_ratio=args.dynamic_ratio,
    )
    k1 = config.num_vehicles - 1 if args.k1 is None else args.k1
    k2 = config.num_customers if args.k2 is None else args.k2
    env = VRPTW(config)
    policy = heuristic_policies(config)[args.policy]

    reset_key, policy_key = jax.random.split(jax.random.key(args.seed))
    state, timestep = batch_reset(env, reset_key, 1, k1, k2)
    run = jax.jit(lambda key, s, ts: rollout(env, policy, key, s, ts))
    final, _, trajectory = run(policy_key, state, timestep)

    status = np.asarray(final.status[0])
    title = f"policy {args.policy}, k = ({k1}, {k2}), dynamic ratio {args.dynamic_ratio:g}"
    title += f", seed {args.seed}"
    path = save_episode_png(
        args.out,
        config,
        take_instance(state.instance, 0),
        take_instance(trajectory, 0),
        status,
        title=title,
    )
    served, late = int(np.sum(status == SERVED)), int(np.sum(status == LATE))
    expired = config.num_customers - served - late
    print(path)
    print(
        f"served {served}  late {late}  expired {expired}  "
        f"total reward {float(final.total_reward[0]):g}"
    )


if __name__ == "__main__":
    main()
