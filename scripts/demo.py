"""The quickstart job: roll out a batch of episodes with every heuristic policy, print a
results table and write a picture of one episode.

    python scripts/demo.py                      # N=50, M=10, batch 512, PO view k=(9, 20)
    python scripts/demo.py --dynamic-ratio 0.3 --k2 50 --out demo_episode.png
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from jaxvrp import EXPIRED, LATE, SERVED, VRPTW, EnvConfig, batch_reset, heuristic_policies, rollout


def summarize(name: str, final, traj, seconds: float) -> dict:
    reward = np.asarray(final.total_reward)
    status = np.asarray(final.status)
    live = int(np.asarray(traj.valid).sum())
    half_width = 1.96 * reward.std(ddof=1) / np.sqrt(len(reward)) if len(reward) > 1 else 0.0
    return {
        "policy": name,
        "reward": reward.mean(),
        "ci95": half_width,
        "served": (status == SERVED).sum(1).mean(),
        "late": (status == LATE).sum(1).mean(),
        "expired": (status == EXPIRED).sum(1).mean(),
        "decisions": live / len(reward),
        "steps_per_s": live / seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--customers", type=int, default=50)
    parser.add_argument("--vehicles", type=int, default=10)
    parser.add_argument("--batch", type=int, default=512)
    parser.add_argument("--k1", type=int, default=None, help="default M-1")
    parser.add_argument("--k2", type=int, default=20)
    parser.add_argument("--dynamic-ratio", type=float, default=0.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="demo_episode.png", help="picture of one episode")
    args = parser.parse_args()

    k1 = args.vehicles - 1 if args.k1 is None else args.k1
    config = EnvConfig(
        num_customers=args.customers,
        num_vehicles=args.vehicles,
        dynamic_ratio=args.dynamic_ratio,
        max_k2=min(args.k2, args.customers),
    )
    env = VRPTW(config)
    print(
        f"jaxvrp demo: {args.batch} episodes, N={args.customers} customers, "
        f"M={args.vehicles} vehicles, k=({k1}, {args.k2}), dynamic ratio {args.dynamic_ratio}, "
        f"jax {jax.__version__} on {jax.default_backend()}"
    )
    state, ts = batch_reset(env, jax.random.key(args.seed), args.batch, k1, args.k2)
    rows, finals = [], {}
    for name, policy in heuristic_policies(config).items():
        run = jax.jit(lambda key, s, t, p=policy: rollout(env, p, key, s, t))
        t0 = time.perf_counter()
        jax.block_until_ready(run(jax.random.key(1), state, ts))
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        final, _, traj = jax.block_until_ready(run(jax.random.key(1), state, ts))
        seconds = time.perf_counter() - t0
        rows.append(summarize(name, final, traj, seconds) | {"compile_s": compile_s})
        finals[name] = (final, traj)
        print(f"  {name}: compiled in {compile_s:.1f} s, ran in {seconds * 1e3:.0f} ms", flush=True)

    print()
    header = ("policy", "reward (95% CI)", "served", "late", "expired", "decisions", "inst-steps/s")
    print(f"{header[0]:<24}" + "".join(f"{h:>16}" for h in header[1:]))
    for r in rows:
        cells = [f"{r['reward']:.2f} ± {r['ci95']:.2f}"]
        cells += [f"{r[k]:.1f}" for k in ("served", "late", "expired", "decisions")]
        cells.append(f"{r['steps_per_s']:,.0f}")
        print(f"{r['policy']:<24}" + "".join(f"{c:>16}" for c in cells))

    try:
        from jaxvrp.env.viewer import save_episode_png, take_instance
    except ImportError:
        print("\n(no picture: pip install 'jaxvrp[plot]' for matplotlib)")
        return
    best = max(rows, key=lambda r: r["reward"])["policy"]
    final, traj = finals[best]
    path = save_episode_png(
        args.out,
        config,
        take_instance(state.instance, 0),
        take_instance(traj, 0),
        np.asarray(final.status[0]),
        title=f"{best}, episode 0 of the batch, k = ({k1}, {args.k2})",
    )
    print(f"\nwrote {path} (episode 0 with {best})")


if __name__ == "__main__":
    main()
