"""Environment throughput by problem size: live instance-steps per second of a rollout,
compile times and program size, for N = 50 ... 2,000 customers
(M = N / 5 vehicles) with a PO view (k2 = 20) and the full view; beside it, the policy's
per-decision cost on the PO view (the `cpu` preset's model, greedy) and its per-episode
encoder; optionally the same environment measurements of another checkout of jaxvrp
(`--baseline-src`, the code before a change) in the same run.

The rollout is the shared `rollout` (`jit`, or `pmap` over two devices) of the
earliest-due rule over its first `--rollout-steps` decisions (whole episodes where they
are shorter), from a fresh batch. An instance-step is one live decision of one instance:
steps taken after an episode has ended are not counted. Long scans matter at large N:
an instance's speed table is M x (N+1) floats (100 MB for a batch of 128 at N = 1,000),
and a short scan of a few steps is dominated by copying that carry in and out. "step
compile s" and "step HLO lines" are those of `jit(vmap(env.step))` alone (the size of
its optimised HLO text, which must not grow with N).

    python benchmarks/env_throughput.py                        # writes results/env_throughput.*
    python benchmarks/env_throughput.py --baseline-src /tmp/base   # + the code in /tmp/base
    python benchmarks/env_throughput.py --quick                # N = 50 and 1,000, for a smoke test
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import SETUPS, machine_info, markdown_table, run_worker, timed, write_results

SIZES = [50, 100, 200, 500, 1000, 2000]
QUICK_SIZES = [50, 1000]
MIN_TIMING_S = 0.5  # each timing runs back-to-back calls for at least this long
PO_K1, PO_K2 = 9, 20  # the PO view: the paper's k1 at M = 10, and k2 = 20


def fleet(n: int) -> int:
    return max(2, n // 5)


def _views(n: int) -> list[tuple[str, int, int]]:
    """(name, k1, k2): the PO view (k1 = 9 nearest vehicles, k2 = 20), the PO view with
    every vehicle (k1 = M-1), the full view."""
    m = fleet(n)
    return [
        (f"PO k1={PO_K1} k2={PO_K2}", min(PO_K1, m - 1), min(PO_K2, n)),
        (f"PO k1=M-1 k2={PO_K2}", m - 1, min(PO_K2, n)),
        ("FO", m - 1, n),
    ]


def compile_and_time(fn, args, repeats: int):
    """(compile s, compiled fn, its output, best seconds per call): compiled ahead of time
    and timed apart; each timing runs back-to-back calls for at least MIN_TIMING_S (short
    rollouts are noisy), best of `repeats`."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    _, once, out = timed(compiled, *args, repeats=1)
    inner = max(1, int(MIN_TIMING_S / once))
    repeats = repeats if once < 2.0 else min(repeats, 2)  # long calls vary less
    _, best, out = timed(compiled, *args, repeats=repeats, inner=inner)
    return compile_s, compiled, out, best


def measure_env(
    setup: str, n: int, view: str, k1: int, k2: int, batch: int, repeats: int, steps: int
) -> dict:
    """One size and view: the env step in short scans of live batches, then a rollout."""
    import jax
    import jax.numpy as jnp

    from jaxvrp import VRPTW, EnvConfig, batch_reset, make_earliest_due_feasible, rollout

    m = fleet(n)
    devices = jax.device_count()
    shard = devices > 1

    def spread(tree):  # [B, ...] -> [D, B/D, ...] placed on the devices
        tree = jax.tree.map(lambda x: x.reshape((devices, -1, *x.shape[1:])), tree)
        return jax.pmap(lambda x: x)(tree)

    config = EnvConfig(num_customers=n, num_vehicles=m, max_k1=k1, max_k2=k2)
    env = VRPTW(config)
    policy = make_earliest_due_feasible(config)
    state, ts = batch_reset(env, jax.random.key(0), batch, k1, k2)
    nodes = jax.jit(jax.vmap(lambda s, t: policy(None, s, t, None)[0]))(state, ts)
    t0 = time.perf_counter()
    step = jax.jit(jax.vmap(env.step)).lower(state, nodes).compile()
    step_compile = time.perf_counter() - t0
    hlo_lines = len(step.as_text().splitlines())

    length = min(steps, config.max_steps)

    def run(key, s, t):
        final, _, traj = rollout(env, policy, key, s, t, num_steps=length)
        return final.total_reward, traj.valid

    if shard:
        roll = jax.pmap(run)
        args = (jax.random.split(jax.random.key(1), devices), *spread((state, ts)))
    else:
        roll = jax.jit(run)
        args = (jax.random.key(1), state, ts)
    roll_compile, roll, (reward, valid), best = compile_and_time(roll, args, repeats)
    roll_live = int(jnp.sum(valid))
    return {
        "setup": setup,
        "N": n,
        "M": m,
        "view": view,
        "K1": k1,
        "K2": k2,
        "batch": batch,
        "step_compile_s": step_compile,  # jit(vmap(step)) alone
        "step_hlo_lines": hlo_lines,
        "rollout_instance_steps_per_s": roll_live / best,
        "rollout_ms_per_batched_step": 1e3 * best / length,
        "rollout_s": best,
        "rollout_compile_s": roll_compile,
        "rollout_live_steps": roll_live,
        "rollout_scan_length": length,
        "rollout_whole_episodes": length == config.max_steps,
        "rollout_mean_reward": float(jnp.mean(reward)),
    }


def measure_policy(setup: str, n: int, batch: int, repeats: int, steps: int) -> dict:
    """The `cpu` preset's model (fresh parameters, greedy) driving a rollout on the PO
    view (k1 = 9, k2 = 20): live decisions per second, and its per-episode encoder
    (`init_carry`) per instance."""
    import jax
    import jax.numpy as jnp

    from jaxvrp import VRPTW, EnvConfig, PolicyModel, batch_reset, make_greedy_policy, rollout
    from jaxvrp.train.config import TrainConfig

    m = fleet(n)
    k1, k2 = min(PO_K1, m - 1), min(PO_K2, n)
    config = EnvConfig(num_customers=n, num_vehicles=m, max_k1=k1, max_k2=k2)
    env = VRPTW(config)
    model = PolicyModel.create(TrainConfig.preset("cpu").model, config)
    params = model.init(jax.random.key(0))
    policy = make_greedy_policy(model, params, record_logits=False)
    state, ts = batch_reset(env, jax.random.key(0), batch, k1, k2)
    length = min(steps, config.max_steps)
    encode = jax.jit(policy.init_carry)
    enc_first, enc_best, carry = timed(encode, state, repeats=repeats)

    def run(key, s, t, carry):
        final, _, traj = rollout(env, policy, key, s, t, carry, num_steps=length)
        return final.total_reward, traj.valid

    args = (jax.random.key(1), state, ts, carry)
    compile_s, _, (_, valid), best = compile_and_time(jax.jit(run), args, repeats)
    live = int(jnp.sum(valid))
    return {
        "setup": setup,
        "N": n,
        "M": m,
        "K1": k1,
        "K2": k2,
        "batch": batch,
        "model": f"cpu preset ({model.model_config.variant}, D={model.model_config.embed_dim})",
        "policy_decisions_per_s": live / best,
        "policy_us_per_decision": 1e6 * best / live,
        "policy_rollout_compile_s": compile_s,
        "encoder_us_per_instance": 1e6 * enc_best / batch,
        "encoder_compile_s": enc_first - enc_best,
        "rollout_scan_length": length,
    }


def worker(args) -> dict:
    """Measures every size (and view) in this process (its core setup fixed at start)."""
    rows, policy_rows = [], []
    for n in args.sizes:
        for view, k1, k2 in _views(n):
            print(f"[env_throughput] {args.worker}: N={n} {view}", file=sys.stderr, flush=True)
            rows.append(
                measure_env(
                    args.worker, n, view, k1, k2, args.batch, args.repeats, args.rollout_steps
                )
            )
        if not args.no_policy:
            print(f"[env_throughput] {args.worker}: policy N={n}", file=sys.stderr, flush=True)
            policy_rows.append(
                measure_policy(args.worker, n, args.batch, args.repeats, args.rollout_steps)
            )
    return {"machine": machine_info(), "rows": rows, "policy_rows": policy_rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--worker", choices=list(SETUPS), help=argparse.SUPPRESS)
    parser.add_argument("--sizes", type=int, nargs="+", default=SIZES, metavar="N")
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=6)
    parser.add_argument("--rollout-steps", type=int, default=512, help="decisions per rollout")
    parser.add_argument("--setups", nargs="+", default=["2-threads"], choices=list(SETUPS))
    parser.add_argument("--no-policy", action="store_true", help="skip the policy rows")
    parser.add_argument("--quick", action="store_true", help="N = 50 and 1,000, fewer repeats")
    parser.add_argument("--baseline-src", help="another jaxvrp checkout to measure beside")
    parser.add_argument(
        "--baseline-max-n", type=int, default=400, help="largest N the baseline runs (400)"
    )
    parser.add_argument(
        "--baseline-rounds", type=int, default=3, help="alternating rounds of both codes (3)"
    )
    parser.add_argument("--out", type=Path, default=None, help="results folder")
    args = parser.parse_args()
    if args.quick:
        args.sizes, args.repeats = QUICK_SIZES, min(args.repeats, 3)

    if args.worker:
        print(json.dumps(worker(args)))
        return

    common = ["--batch", str(args.batch), "--repeats", str(args.repeats)]
    common += ["--rollout-steps", str(args.rollout_steps)]
    rows, policy_rows, machines, base_rows = [], [], {}, []
    for setup in args.setups:
        print(f"[env_throughput] measuring setup {setup} ...", flush=True)
        sizes = ["--sizes", *map(str, args.sizes)]
        out = run_worker(
            __file__, setup, [*common, *sizes, *(["--no-policy"] if args.no_policy else [])]
        )
        machines[setup] = out["machine"]
        rows += out["rows"]
        policy_rows += out["policy_rows"]
        if args.baseline_src:
            # This host's speed is bimodal from one process to the next (the same program
            # measured 0.5x or 1x): the two codes alternate for several rounds in fresh
            # processes and each row keeps its best round.
            small = [n for n in args.sizes if n <= args.baseline_max_n]
            print(f"[env_throughput] baseline {args.baseline_src}, N = {small} ...", flush=True)
            argv = [*common, "--sizes", *map(str, small), "--no-policy"]
            best_new: dict = {}
            best_base: dict = {}
            for _ in range(args.baseline_rounds):
                for src, best in ((None, best_new), (args.baseline_src, best_base)):
                    for r in run_worker(__file__, setup, argv, src=src)["rows"]:
                        key = (r["setup"], r["N"], r["view"])
                        rate = r["rollout_instance_steps_per_s"]
                        if key not in best or rate > best[key]["rollout_instance_steps_per_s"]:
                            best[key] = r
            base_rows += [{**b, "this_code": best_new[k]} for k, b in best_base.items()]

    anchor = {(r["setup"], r["view"]): r for r in rows if r["N"] == min(args.sizes)}
    for r in rows:
        ref = anchor[(r["setup"], r["view"])]
        r["rollout_fraction_of_smallest"] = (
            r["rollout_instance_steps_per_s"] / ref["rollout_instance_steps_per_s"]
        )
    columns = {
        "setup": "setup",
        "N": "N",
        "M": "M",
        "view": "view",
        "step_compile_s": "step compile s",
        "step_hlo_lines": "step HLO lines",
        "rollout_instance_steps_per_s": "rollout live steps/s",
        "rollout_fraction_of_smallest": f"x N={min(args.sizes)}",
        "rollout_compile_s": "rollout compile s",
    }
    tables = [markdown_table(list(columns.values()), [[r[k] for k in columns] for r in rows])]
    if policy_rows:
        pcols = {
            "setup": "setup",
            "N": "N",
            "K1": "K1",
            "K2": "K2",
            "policy_decisions_per_s": "policy decisions/s",
            "policy_us_per_decision": "us/decision",
            "encoder_us_per_instance": "encoder us/instance",
            "policy_rollout_compile_s": "compile s",
        }
        tables.append(
            markdown_table(list(pcols.values()), [[r[k] for k in pcols] for r in policy_rows])
        )
    if base_rows:
        bcols = ["setup", "N", "view", "baseline rollout live steps/s", "this code",
                 "this / baseline", "baseline compile s", "baseline HLO lines"]  # fmt: skip
        brows = []
        for b in base_rows:
            r = b["this_code"]
            brows.append([b["setup"], b["N"], b["view"], b["rollout_instance_steps_per_s"],
                          r["rollout_instance_steps_per_s"],
                          r["rollout_instance_steps_per_s"] / b["rollout_instance_steps_per_s"],
                          b["step_compile_s"], b["step_hlo_lines"]])  # fmt: skip
        tables.append(markdown_table(bcols, brows))
    m0 = next(iter(machines.values()))
    header = (
        f"Batch {args.batch}, M = N/5, earliest-due rule. CPU: {m0['cpu']} "
        f"({m0['cpu_count']} cores), jax {m0['jax']} on {m0['backend']}. Setups: "
        "1-core = taskset -c 0 and single-threaded XLA; 2-threads = one XLA device using "
        "both cores; 2-devices = two host devices, the batch split in two with pmap.\n"
        f"Rollout = the first {args.rollout_steps} decisions of `rollout` (whole episodes "
        "where shorter); step compile s / HLO lines = jit(vmap(step)) alone; "
        "an instance-step is one live decision. Policy = the cpu preset's model (fresh "
        "parameters, greedy) on the PO view k1 = 9, k2 = 20, same batch and rollout length."
        + (
            f" Baseline = {args.baseline_src}, same run: both codes alternate in fresh "
            f"processes for {args.baseline_rounds} rounds, each row its best round."
            if args.baseline_src
            else ""
        )
    )
    text = "\n\n".join([header, *tables])
    payload = {
        "machines": machines,
        "rows": rows,
        "policy_rows": policy_rows,
        "baseline_rows": base_rows,
        "baseline_src": args.baseline_src,
        "batch": args.batch,
        "rollout_steps": args.rollout_steps,
    }
    path = write_results("env_throughput", payload, text, args.out)
    print(text)
    print(f"\nwrote {path} and {path.with_suffix('.md')}")


if __name__ == "__main__":
    main()
