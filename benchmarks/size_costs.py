"""What a decision and a training iteration cost as the problem grows: the `cpu` preset's
model (`fast`, width 64) at N customers and M = N/5 vehicles, the PO view k = (9, 20)
(k1 clipped to M-1) and the FO view (M-1, N), optionally against the code before a
change (`--baseline-src`, another jaxvrp checkout) in the same run.

- Decisions (`--decision-sizes`, default 50 200 1000): one decision of the rollout
  policy (`ModelPolicy`, sampling: its view, the forward with the per-episode cache and
  the draw; the environment's step excluded), vmapped over `--batch` live states (after
  a few earliest-due steps), jitted; decisions/s = batch / the best of `--rounds`
  interleaved timings (both codes in this process, the baseline's package copied as
  `jaxvrp_base`). The forward alone (`apply_cached` on the same view) beside it.
- Training (`--train-sizes`, default 50 200 500 1000): one training iteration of each
  stage (`Stage.update`, jitted: the sampling rollout, the frozen expert's forward for
  MACOPO, the loss's forward and backward, the updates) at batch `--train-batch`, each
  (code, stage, size) in a fresh process; compile time apart; instances/s = batch / the
  best of `--train-repeats` iterations (fresh episodes each), and the cost per live
  decision (iteration time / decisions played), which compares sizes and codes whose
  policies end their episodes at other lengths. Fresh parameters (MACOPO's expert too).

One device on both threads. Host, versions and the matmul peak (a same-run anchor) are
stated beside the tables; results/size_costs.{json,md}.

    python benchmarks/size_costs.py --baseline-src /tmp/base
    python benchmarks/size_costs.py --decision-sizes 50 --train-sizes 50 --train-stages expert
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (
    baseline_package,
    machine_info,
    markdown_table,
    matmul_peak,
    run_worker,
    write_results,
)

K1, K2 = 9, 20
STAGES = ("expert", "macopo", "mapg")
WARM_STEPS = 8


def _log(msg: str) -> None:
    print(f"[size_costs] {msg}", file=sys.stderr, flush=True)


def fleet(n: int) -> int:
    return max(2, n // 5)


# ---------------------------------------------------------------- decisions


def decision_fns(pkg, n: int, view: str, batch: int):
    """(jitted decision, jitted forward, their args) of `pkg`'s cpu model at size n."""
    import jax

    train_config = importlib.import_module(pkg.__name__ + ".train.config")
    model_mod = importlib.import_module(pkg.__name__ + ".policy.model")
    m = fleet(n)
    k1, k2 = min(K1, m - 1), (min(K2, n) if view == "po" else n)
    cfg = pkg.EnvConfig(num_customers=n, num_vehicles=m, max_k1=k1, max_k2=k2)
    env = pkg.VRPTW(cfg)
    state, ts = pkg.batch_reset(env, jax.random.key(2), batch, k1, k2)
    rule = pkg.make_earliest_due_feasible(cfg)

    def warm(state, ts):
        def body(carry, _):
            s, t = carry
            node, _, _ = jax.vmap(rule, in_axes=(None, 0, 0, None))(None, s, t, None)
            return jax.vmap(env.step)(s, node), None

        return jax.lax.scan(body, (state, ts), None, length=WARM_STEPS)[0]

    state, ts = jax.jit(warm)(state, ts)
    model = pkg.PolicyModel.create(train_config.TrainConfig.preset("cpu").model, cfg)
    params = model.init(jax.random.key(1))
    policy = model_mod.ModelPolicy(model, params, view=view, record_logits=False)
    carry = jax.jit(policy.init_carry)(state)
    keys = jax.random.split(jax.random.key(3), batch)

    def decide(keys, state, ts, carry):
        return jax.vmap(policy)(keys, state, ts, carry)[0]

    obs = jax.jit(jax.vmap(policy.observation))(state, ts)

    def forward(carry, obs):
        return jax.vmap(model.apply_cached, in_axes=(None, 0, 0))(params, carry, obs)

    return (jax.jit(decide), (keys, state, ts, carry)), (jax.jit(forward), (carry, obs))


def measure_decisions(codes: dict, sizes: list[int], batch: int, rounds: int) -> list[dict]:
    import jax

    rows = []
    for n in sizes:
        for view in ("po", "fo"):
            built = {}
            row = {"N": n, "M": fleet(n), "view": view}
            for tag, pkg in codes.items():
                (dec, dargs), (fwd, fargs) = decision_fns(pkg, n, view, batch)
                t0 = time.perf_counter()
                dec = dec.lower(*dargs).compile()
                fwd = fwd.lower(*fargs).compile()
                row[f"{tag}_compile_s"] = time.perf_counter() - t0
                jax.block_until_ready((dec(*dargs), fwd(*fargs)))
                built[tag] = (dec, dargs, fwd, fargs)
            best = {(tag, part): float("inf") for tag in codes for part in ("dec", "fwd")}
            for _ in range(rounds):
                for tag, (dec, dargs, fwd, fargs) in built.items():
                    for part, fn, args in (("dec", dec, dargs), ("fwd", fwd, fargs)):
                        t0 = time.perf_counter()
                        jax.block_until_ready(fn(*args))
                        best[tag, part] = min(best[tag, part], time.perf_counter() - t0)
            for tag in codes:
                row[f"{tag}_decisions_per_s"] = batch / best[tag, "dec"]
                row[f"{tag}_us_per_decision"] = best[tag, "dec"] / batch * 1e6
                row[f"{tag}_forward_us"] = best[tag, "fwd"] / batch * 1e6
            if "baseline" in codes:
                row["speedup"] = row["this_decisions_per_s"] / row["baseline_decisions_per_s"]
            _log(json.dumps(row))
            rows.append(row)
    return rows


# ---------------------------------------------------------------- training


def fresh_stage(stage: str, n: int, batch: int):
    """(Stage, its initial TrainState, the expert's parameters or None) of `stage` with
    the `cpu` preset at N = n, M = N/5, k = (9, 20) (k1 clipped), fresh parameters (a
    fresh expert for MACOPO)."""
    import jax

    from jaxvrp import EnvConfig, PolicyModel, TrainConfig
    from jaxvrp.train.stages import Stage

    m = fleet(n)
    ks = {} if stage == "expert" else {"k1_range": (min(K1, m - 1),) * 2, "k2_range": (K2, K2)}
    config = TrainConfig.preset(
        "cpu", stage, env=EnvConfig(num_customers=n, num_vehicles=m), batch_size=batch, **ks
    )
    config = dataclasses.replace(config, model=config.model.resolved())
    expert = None
    if stage == "macopo":
        expert_cfg = dataclasses.replace(config, stage="expert", k1_range=None, k2_range=None)
        expert = PolicyModel.create(expert_cfg.model, expert_cfg.stage_env)
    st = Stage.create(config, expert)
    expert_params = expert.init(jax.random.key(5)) if expert is not None else None
    return st, st.init(jax.random.key(0)), expert_params


def train_worker(stage: str, n: int, batch: int, repeats: int) -> dict:
    """One (stage, size) of the code on the path: compile and time `Stage.update`."""
    import jax

    import jaxvrp

    st, state, expert_params = fresh_stage(stage, n, batch)
    update = jax.jit(st.update)
    t0 = time.perf_counter()
    compiled = update.lower(state, expert_params).compile()
    compile_s = time.perf_counter() - t0
    state, metrics = jax.block_until_ready(compiled(state, expert_params))  # warm-up
    best, decisions = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, metrics = jax.block_until_ready(compiled(state, expert_params))
        seconds = time.perf_counter() - t0
        if seconds < best:
            best, decisions = seconds, float(metrics["decisions"]) * batch
    return {
        "code": str(Path(jaxvrp.__file__).resolve().parent.parent),
        "compile_s": compile_s,
        "seconds": best,
        "instances_per_s": batch / best,
        "decisions": decisions,
        "us_per_decision": best / decisions * 1e6,
    }


def measure_training(
    srcs: dict, stages: list[str], sizes: list[int], batch: int, repeats: int
) -> list[dict]:
    rows = []
    for n in sizes:
        for stage in stages:
            row = {"N": n, "M": fleet(n), "stage": stage}
            for tag, src in srcs.items():
                argv = ["--stage", stage, "--n", str(n), "--batch", str(batch)]
                argv += ["--repeats", str(repeats)]
                try:
                    out = run_worker(__file__, "2-threads", argv, src=src)
                except RuntimeError as e:  # e.g. out of memory: said in the table
                    _log(f"{tag} {stage} N={n} failed: {str(e)[-300:]}")
                    out = {"failed": str(e).strip().splitlines()[-1][:200]}
                row[tag] = out
            if "baseline" in row and "failed" not in row["baseline"] | row["this"]:
                row["speedup"] = row["this"]["instances_per_s"] / row["baseline"]["instances_per_s"]
                row["speedup_per_decision"] = (
                    row["baseline"]["us_per_decision"] / row["this"]["us_per_decision"]
                )
            _log(json.dumps(row))
            rows.append(row)
    return rows


# ---------------------------------------------------------------- tables


def decision_table(rows: list[dict], codes: list[str]) -> str:
    headers = ["N", "M", "view"]
    for tag in codes:
        headers += [f"{tag} decisions/s", f"{tag} us/decision", f"{tag} forward us"]
    if "baseline" in codes:
        headers.append("this / baseline")
    out = []
    for r in rows:
        line = [r["N"], r["M"], r["view"]]
        for tag in codes:
            line += [
                r[f"{tag}_decisions_per_s"],
                r[f"{tag}_us_per_decision"],
                r[f"{tag}_forward_us"],
            ]
        if "baseline" in codes:
            line.append(f"{r['speedup']:.2f}x")
        out.append(line)
    return markdown_table(headers, out)


def training_table(rows: list[dict], codes: list[str]) -> str:
    headers = ["N", "M", "stage"]
    for tag in codes:
        headers += [f"{tag} instances/s", f"{tag} us / decision", f"{tag} compile s"]
    if "baseline" in codes:
        headers += ["this / baseline (instances/s)", "(per decision)"]
    out = []
    for r in rows:
        line = [r["N"], r["M"], r["stage"]]
        for tag in codes:
            c = r[tag]
            if "failed" in c:
                line += [f"failed ({c['failed']})", "-", "-"]
            else:
                line += [c["instances_per_s"], c["us_per_decision"], c["compile_s"]]
        if "baseline" in codes:
            ok = "speedup" in r
            line += [f"{r['speedup']:.2f}x" if ok else "-"]
            line += [f"{r['speedup_per_decision']:.2f}x" if ok else "-"]
        out.append(line)
    return markdown_table(headers, out)


def per_decision_ratios(rows: list[dict], codes: list[str]) -> list[str]:
    """The cost of a decision of each stage at the largest size over the smallest's."""
    lines = []
    sizes = sorted({r["N"] for r in rows})
    if len(sizes) < 2:
        return lines
    lo, hi = sizes[0], sizes[-1]
    for stage in sorted({r["stage"] for r in rows}):
        at = {r["N"]: r for r in rows if r["stage"] == stage}
        for tag in codes:
            a, b = at[lo][tag], at[hi][tag]
            if "failed" in a or "failed" in b:
                continue
            ratio = b["us_per_decision"] / a["us_per_decision"]
            lines.append(f"- {stage}, {tag}: a decision at N = {hi} costs {ratio:.2f}x N = {lo}'s")
    return lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--stage", help=argparse.SUPPRESS)
    p.add_argument("--n", type=int, help=argparse.SUPPRESS)
    p.add_argument("--batch", type=int, default=64, help="decisions per timed call (64)")
    p.add_argument("--repeats", type=int, default=2, help=argparse.SUPPRESS)
    p.add_argument("--decision-sizes", nargs="*", type=int, default=[50, 200, 1000])
    p.add_argument("--train-sizes", nargs="*", type=int, default=[50, 200, 500, 1000])
    p.add_argument("--train-stages", nargs="+", default=list(STAGES), choices=STAGES)
    p.add_argument("--train-batch", type=int, default=32, help="episodes per iteration (32)")
    p.add_argument("--train-repeats", type=int, default=2, help="timed iterations (2)")
    p.add_argument("--rounds", type=int, default=5, help="interleaved decision timings (5)")
    p.add_argument("--baseline-src", type=Path, help="another jaxvrp checkout to time beside")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    if args.worker:
        print(json.dumps(train_worker(args.stage, args.n, args.batch, args.repeats)))
        return

    import jaxvrp

    codes = {"this": jaxvrp}
    srcs = {"this": str(Path(jaxvrp.__file__).resolve().parent.parent)}
    if args.baseline_src:
        codes["baseline"] = importlib.import_module(baseline_package(args.baseline_src))
        srcs["baseline"] = str(args.baseline_src.resolve())
    peak_before = matmul_peak()
    decisions = measure_decisions(codes, args.decision_sizes, args.batch, args.rounds)
    training = measure_training(
        srcs, args.train_stages, args.train_sizes, args.train_batch, args.train_repeats
    )
    peak_after = matmul_peak()
    machine = machine_info()
    tags = list(codes)
    parts = [
        f"{machine['cpu']} ({machine['cpu_count']} cores), jax {machine['jax']} on "
        f"{machine['backend']}, one device on both threads; matmul peak "
        f"{peak_before:.0f} / {peak_after:.0f} GFLOP/s before / after (the same-run "
        "anchor). `cpu` preset model (fast, width 64), fresh parameters, M = N/5, PO view "
        f"k = ({K1}, {K2}) (k1 clipped to M-1), FO view (M-1, N)."
        + (f" Baseline: {srcs['baseline']}." if "baseline" in srcs else ""),
        "",
        f"Decisions (batch {args.batch}, the environment's step excluded; best of "
        f"{args.rounds} interleaved timings):",
        "",
        decision_table(decisions, tags) if decisions else "(none)",
        "",
        f"Training iterations (batch {args.train_batch}, one process per row and code, best "
        f"of {args.train_repeats} iterations after a warm-up):",
        "",
        training_table(training, tags) if training else "(none)",
        "",
        *per_decision_ratios(training, tags),
    ]
    table = "\n".join(parts)
    payload = {
        "machine": machine,
        "matmul_peak_gflops": [peak_before, peak_after],
        "decisions": decisions,
        "training": training,
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
    }
    path = write_results("size_costs", payload, table, args.out)
    print(table)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
