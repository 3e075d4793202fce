"""Environment throughput: instance-steps per second of the batched step and of a greedy
`rollout`, on every core setup of this host, against the plain NumPy reference env.

The step is timed as `jit` (or `pmap`, for two devices) of a 16-step `lax.scan` of
`vmap(env.step)`, started from live batches along greedy episodes, so Python dispatch
and the returned-state copy of a lone call are not counted. An instance-step is one live
decision of one instance: steps taken after an episode has ended are not counted, and the
whole observation is an output (nothing optimised away).

    python benchmarks/env_throughput.py            # all setups, writes results/env_throughput.*
    python benchmarks/env_throughput.py --quick    # smaller, for a smoke test
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import SETUPS, machine_info, markdown_table, run_worker, timed, write_results

SIZES = [(50, 10), (100, 10)]
PO_K2 = 20
STEP_CHUNK = 16  # steps per timed scan in the env-step measurement


def _views(n: int) -> list[tuple[str, int]]:
    return [("PO k2=20", PO_K2), ("FO k2=N", n)]


def measure(setup: str, n: int, m: int, view: str, k2: int, batch: int, repeats: int) -> dict:
    """One size and view: the env step in short scans of live batches, then a rollout."""
    import jax
    import jax.numpy as jnp

    from jaxvrp import VRPTW, EnvConfig, batch_reset, make_earliest_due_feasible, rollout

    devices = jax.device_count()
    shard = devices > 1

    def spread(tree):  # [B, ...] -> [D, B/D, ...] placed on the devices
        tree = jax.tree.map(lambda x: x.reshape((devices, -1, *x.shape[1:])), tree)
        return jax.pmap(lambda x: x)(tree)

    config = EnvConfig(num_customers=n, num_vehicles=m, max_k2=k2)
    env = VRPTW(config)
    policy = make_earliest_due_feasible(config)
    state, ts = batch_reset(env, jax.random.key(0), batch, m - 1, k2)
    act = jax.jit(jax.vmap(lambda s, t: policy(None, s, t, None)[0]))
    step1 = jax.jit(jax.vmap(env.step))
    t0 = time.perf_counter()
    jax.block_until_ready(step1(state, act(state, ts)))
    step_compile = time.perf_counter() - t0
    # Start batches along greedy episodes (early, middle, late decisions).
    starts = []
    s, t = state, ts
    for depth in range(3 * STEP_CHUNK):
        if depth % STEP_CHUNK == 0:
            starts.append((s, t))
        s, t = step1(s, act(s, t))

    def body(carry, _):
        s, t = carry
        live = ~s.done
        s, t = jax.vmap(env.step)(s, t.observation.customer_nodes[:, 0])
        return (s, t), jnp.sum(live)

    def steps(s, t):
        # STEP_CHUNK consecutive steps, each taking the nearest observed customer (one
        # slot read, so the time is the env's). The final timestep is an output, so every
        # step's whole observation is computed.
        (s, t), live = jax.lax.scan(body, (s, t), None, length=STEP_CHUNK)
        return s, t, jnp.sum(live)

    chunk = jax.pmap(steps) if shard else jax.jit(steps)
    if shard:
        starts = [spread(snap) for snap in starts]
    elapsed, live, chunk_compile = 0.0, 0, None
    for snap in starts:
        first, best, out = timed(chunk, *snap, repeats=repeats)
        chunk_compile = first - best if chunk_compile is None else chunk_compile
        elapsed += best
        live += int(jnp.sum(out[2]))

    def run(key, s, t):
        final, _, traj = rollout(env, policy, key, s, t)
        return final, traj

    if shard:
        roll = jax.pmap(run)
        args = (jax.random.split(jax.random.key(1), devices), *spread((state, ts)))
    else:
        roll = jax.jit(run)
        args = (jax.random.key(1), state, ts)
    first, best, (final, traj) = timed(roll, *args, repeats=max(2, repeats // 2))
    roll_live = int(jnp.sum(traj.valid))
    return {
        "setup": setup,
        "N": n,
        "M": m,
        "view": view,
        "K2": k2,
        "batch": batch,
        "step_instance_steps_per_s": live / elapsed,
        "step_ms_per_batched_step": 1e3 * elapsed / (len(starts) * STEP_CHUNK),
        "step_live_fraction": live / (batch * len(starts) * STEP_CHUNK),
        "step_compile_s": step_compile,  # jit(vmap(step)) alone
        "step_scan_compile_s": chunk_compile,  # the timed 16-step scan
        "rollout_instance_steps_per_s": roll_live / best,
        "rollout_s": best,
        "rollout_compile_s": first - best,
        "rollout_live_steps": roll_live,
        "rollout_scan_length": config.max_steps,
        "rollout_mean_reward": float(jnp.mean(final.total_reward)),
    }


def worker(setup: str, batch: int, repeats: int, sizes) -> dict:
    """Measures every size and view in this process (its core setup fixed at start)."""
    rows = [
        measure(setup, n, m, view, k2, batch, repeats) for n, m in sizes for view, k2 in _views(n)
    ]
    return {"machine": machine_info(), "rows": rows}


def reference_baseline(n: int, m: int, k2: int, seconds: float) -> dict:
    """The plain NumPy reference env, one instance at a time, greedy (earliest due)."""
    import jax
    import numpy as np

    from jaxvrp import VRPTW, EnvConfig
    from jaxvrp.env.reference import ReferenceEnv

    config = EnvConfig(num_customers=n, num_vehicles=m, max_k2=k2)
    env = VRPTW(config)
    steps, episodes, busy = 0, 0, 0.0
    key = jax.random.key(0)
    while busy < seconds:
        key, sub = jax.random.split(key)
        inst = jax.tree.map(np.asarray, env.generate(sub))
        t0 = time.perf_counter()
        ref = ReferenceEnv(config, inst, m - 1, k2)
        obs = ref.reset()
        done = False
        while not done:
            f = obs["customer_features"]
            ok = obs["customer_mask"] & (f[:, 2] / config.mean_speed <= f[:, 4])
            slot = np.argmin(np.where(ok, f[:, 4], np.inf))
            node = int(obs["customer_nodes"][slot]) if ok.any() else 0
            obs, _, done, _ = ref.step(node)
            steps += 1
        busy += time.perf_counter() - t0
        episodes += 1
    return {"N": n, "M": m, "K2": k2, "steps_per_s": steps / busy, "episodes": episodes}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--worker", choices=list(SETUPS), help=argparse.SUPPRESS)
    parser.add_argument("--batch", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--setups", nargs="+", default=list(SETUPS), choices=list(SETUPS))
    parser.add_argument("--quick", action="store_true", help="N=50 only, fewer repeats")
    parser.add_argument("--out", type=Path, default=None, help="results folder")
    args = parser.parse_args()
    sizes = SIZES[:1] if args.quick else SIZES
    if args.quick:
        args.repeats = min(args.repeats, 3)

    if args.worker:
        print(json.dumps(worker(args.worker, args.batch, args.repeats, sizes)))
        return

    rows, machines = [], {}
    for setup in args.setups:
        print(f"[env_throughput] measuring setup {setup} ...", flush=True)
        extra = ["--batch", str(args.batch), "--repeats", str(args.repeats)]
        out = run_worker(__file__, setup, extra + (["--quick"] if args.quick else []))
        machines[setup] = out["machine"]
        rows += out["rows"]
    print("[env_throughput] measuring the NumPy reference env ...", flush=True)
    seconds = 1.0 if args.quick else 3.0
    refs = [reference_baseline(n, m, k2, seconds) for n, m in sizes for _, k2 in _views(n)]
    ref_rate = {(r["N"], r["K2"]): r["steps_per_s"] for r in refs}
    for row in rows:
        numpy_rate = ref_rate[(row["N"], row["K2"])]
        row["step_speedup_vs_numpy"] = row["step_instance_steps_per_s"] / numpy_rate

    columns = {
        "setup": "setup",
        "N": "N",
        "view": "view",
        "step_instance_steps_per_s": "step inst-steps/s",
        "step_ms_per_batched_step": "ms/step",
        "step_scan_compile_s": "compile s",
        "rollout_instance_steps_per_s": "rollout inst-steps/s",
        "rollout_compile_s": "rollout compile s",
        "step_speedup_vs_numpy": "x NumPy",
    }
    table = markdown_table(list(columns.values()), [[r[k] for k in columns] for r in rows])
    ref_table = markdown_table(
        ["NumPy reference (1 instance at a time)", "N", "K2", "steps/s"],
        [["greedy episodes", r["N"], r["K2"], r["steps_per_s"]] for r in refs],
    )
    m0 = next(iter(machines.values()))
    header = (
        f"Batch {args.batch}, M=10, greedy = earliest-due-feasible. CPU: {m0['cpu']} "
        f"({m0['cpu_count']} cores), jax {m0['jax']} on {m0['backend']}.\n"
        "Setups: 1-core = taskset -c 0 and single-threaded XLA; 2-threads = one XLA device "
        "using both cores; 2-devices = --xla_force_host_platform_device_count=2, the batch "
        "split in two with pmap.\nStep = 16-step lax.scan chunks of vmap(step) from live "
        "batches; compile s = that chunk's compile. An instance-step is one live decision "
        "(ended episodes are not counted)."
    )
    text = "\n\n".join([header, table, ref_table])
    payload = {"machines": machines, "rows": rows, "numpy_reference": refs, "batch": args.batch}
    path = write_results("env_throughput", payload, text, args.out)
    print(text)
    print(f"\nwrote {path} and {path.with_suffix('.md')}")


if __name__ == "__main__":
    main()
