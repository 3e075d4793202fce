"""Policy throughput: forward decisions per second, FLOPs and the fraction of this host's
matmul peak reached by each policy variant and width, the training path (rollout, then
forward + backward of two policy-gradient losses), and the cost of drawing the action.

Everything is measured in one worker process per core setup (default: 2-threads), at
N=50 customers and M=10 vehicles:

- peak: `jit(a @ b)` on float32 n x n matrices (n = 2048 and 4096), best of the
  repeats, 2 n^3 / t; the best size is the peak every fraction refers to. It is measured
  first and last in the same run as the models (the better counts), since the host's
  speed drifts; the cores other processes keep busy during each phase are reported too.
- forward, for variant (fast, transformer) x width (default `ModelConfig(variant=v)`,
  small `ModelConfig.small(variant=v)`, and for `fast` 3-rounds
  `ModelConfig(variant="fast", decoder_layers=3)`) x view (PO: k1=9, k2=20 of
  `EnvConfig(max_k2=20)`; FO: `env.observe_full`, K2=N): the vmapped policy on a batch
  of observations of live states (reset, then a few earliest-due-feasible steps). `fast` is timed as
  `apply_cached` (the rollout's per-decision cost) on caches from `init_cache` (timed
  too, once per episode), and as the uncached `apply`; `transformer` as `apply`. Each
  batched call also runs as `lax.map` over sub-batches of 32 (`--sub-batch`). FLOPs
  per decision come from `jaxvrp.policy.cost.policy_flops` (XLA's count of one decision);
  GFLOP/s = FLOPs per decision x decisions per second.
- training, per variant x width on the PO env: a jitted `rollout` of
  `make_sampling_policy` recording the PO and FO observations, then
  `jit(value_and_grad(loss))` of two losses through `PolicyModel.apply_batch`:
  stage 2 = PO logits + centralized (FO) values in one pass (`critic_observations`),
  plus the frozen expert's FO logits (forward only); stage 1 = logits and values both
  from the FO view, on a second rollout that acts on the FO view.
  The loss is REINFORCE with the value as baseline plus the squared value error, means
  over live decisions, from the library's losses (`jaxvrp.train.losses`). `transformer`
  trains at a smaller batch (`--train-batch-transformer`, default 64): on this 2-core
  host one stage-2 step of even its small width takes ~100 s at batch 512.
- sampling: `vmap(sample_slot)` against `vmap(jax.random.categorical)` on [B, 51] logits
  with about half the slots masked.

Compile time (trace + XLA compile, from `jit(f).lower(...).compile()`) is reported apart
from the steady time: the best of the repeats of the compiled call (`timed`) after one
warm-up run. Batch 512 (`--batch`) for the forward, sampling and `fast` training.

    python benchmarks/policy_throughput.py           # writes results/policy_throughput.*
    python benchmarks/policy_throughput.py --quick   # batch 128, small width only
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import (
    SETUPS,
    best_matmul_peak,
    machine_info,
    markdown_table,
    run_worker,
    timed,
    write_results,
)

N, M = 50, 10
K1, PO_K2 = M - 1, 20
VARIANTS = ("fast", "transformer")
WIDTHS = ("default", "small", "3-rounds")  # 3-rounds: default, decoder_layers=3 (fast only)
WARM_STEPS = 12  # earliest-due-feasible steps before the forward observations are taken
CHUNK = 16  # apply_batch's time chunk (its default)


def _log(msg: str) -> None:
    print(f"[policy_throughput worker] {msg}", file=sys.stderr, flush=True)


def _model_config(variant: str, width: str):
    from jaxvrp import ModelConfig

    if width == "small":
        return ModelConfig.small(variant=variant)
    if width == "3-rounds":
        return ModelConfig(variant=variant, decoder_layers=3)
    return ModelConfig(variant=variant)


def _applies(variant: str, width: str) -> bool:
    """decoder_layers only changes `fast`."""
    return width != "3-rounds" or variant == "fast"


def _cost(compiled) -> dict:
    """XLA's FLOP and byte counts of a compiled program and its kernels (top-level
    operations, `jaxvrp.policy.cost.entry_kernels`). FLOPs and bytes are only meaningful
    without loops: a scan or lax.map body is counted once, and so are identical branches
    of several conds."""
    from jaxvrp.policy.cost import compiled_cost

    cost = compiled_cost(compiled)
    return {"flops": cost.flops, "bytes": cost.bytes, "kernels": cost.kernels}


def bench(fn, *args, repeats: int, budget_s: float) -> dict:
    """Compiles the jitted `fn` for `args` ahead of time (the compile time), runs it once
    to warm up (a compiled program's first run is up to ~5x slower on this host: buffer
    allocation), then times 1 to `repeats` steady calls, as many as fit in `budget_s`
    (best of a `timed` block). Returns compile_s, first_run_s, best_s, out and `_cost`'s
    flops, bytes and kernels."""
    import jax

    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    warm, _, out = timed(compiled, *args, repeats=0)
    calls = max(1, min(repeats, int(budget_s / max(warm, 1e-9))))
    steady, best, out = timed(compiled, *args, repeats=calls - 1)
    return {
        "compile_s": compile_s,
        "first_run_s": warm,
        "best_s": min(steady, best),
        **_cost(compiled),
        "out": out,
    }


def live_observations(batch: int):
    """A batch of live states of the PO env after WARM_STEPS greedy steps, with their
    PO observations (K2=20) and FO observations (K2=N)."""
    import jax

    from jaxvrp import VRPTW, EnvConfig, batch_reset, make_earliest_due_feasible

    config = EnvConfig(num_customers=N, num_vehicles=M, max_k2=PO_K2)
    env = VRPTW(config)
    greedy = make_earliest_due_feasible(config)
    act = jax.jit(jax.vmap(lambda s, t: greedy(None, s, t, None)[0]))
    step = jax.jit(jax.vmap(env.step))
    state, ts = batch_reset(env, jax.random.key(0), batch, K1, PO_K2)
    for _ in range(WARM_STEPS):
        state, ts = step(state, act(state, ts))
    full = jax.jit(jax.vmap(env.observe_full))(state)
    return config, state, {"PO": ts.observation, "FO": full}


def sub_batched(fn, size: int):
    """`fn(params, *xs)` over [B, ...] inputs as `lax.map` over [B/size, size, ...]."""
    import jax

    def run(params, *xs):
        xs = jax.tree.map(lambda x: x.reshape((-1, size, *x.shape[1:])), xs)
        out = jax.lax.map(lambda x: fn(params, *x), xs)
        return jax.tree.map(lambda y: y.reshape((-1, *y.shape[2:])), out)

    return run


def forward_rows(variant, width, state, observations, batch, sub, repeats, budget):
    """Rows of the forward table for one variant and width (both views)."""
    import jax

    from jaxvrp import EnvConfig, PolicyModel
    from jaxvrp.policy.cost import policy_flops

    model = PolicyModel.create(_model_config(variant, width), EnvConfig(max_k2=PO_K2))
    params = model.init(jax.random.key(1))
    flops = policy_flops(model, params)
    base = {
        "variant": variant,
        "width": width,
        "embed_dim": model.model_config.embed_dim,
        "num_layers": model.model_config.num_layers,
        "params": model.num_params(params),
        "batch": batch,
        "flops": flops,
        "episode_mflop": flops["episode_cache"] / 1e6,
    }
    rows = []

    def add(view, mode, fn, args, flop, per="decision"):
        r = bench(fn, params, *args, repeats=repeats, budget_s=budget)
        # XLA's count of the whole batched program, per decision: a check of the per-
        # decision count (not for lax.map, whose loop body XLA counts once).
        loop = "lax.map" in mode
        xla = None if r["flops"] is None or loop else r["flops"] / batch / 1e6
        rate = batch / r["best_s"]
        gflops = flop * rate / 1e9
        rows.append(
            {
                **base,
                "view": view,
                "mode": mode,
                "rate_unit": per,
                "mflop_per_decision": flop / 1e6,
                "decisions_per_s": rate,
                "ms_per_batch": 1e3 * r["best_s"],
                "gflops": gflops,
                "compile_s": r["compile_s"],
                "first_run_s": r["first_run_s"],
                "xla_mflop_per_decision_batched": xla,
                # bytes the batched program's kernels read and write, per decision
                "kb_per_decision": None if r["bytes"] is None or loop else r["bytes"] / batch / 1e3,
                "kernels": r["kernels"],
            }
        )
        _log(f"{variant} {width} {view} {mode}: {rate:,.0f}/s, {gflops:.1f} GFLOP/s")
        return r["out"]

    subs = batch // sub if sub and batch % sub == 0 and batch > sub else 0
    lax_map = f"lax.map {sub}"
    if variant == "fast":
        encode = jax.vmap(model.init_cache, in_axes=(None, 0))
        cache_flops = flops["episode_cache"]
        caches = add("-", "init_cache", encode, (state.instance,), cache_flops, "episode")
        cached = jax.vmap(model.apply_cached, in_axes=(None, 0, 0))
    apply = jax.vmap(model.apply, in_axes=(None, 0))
    for view, obs in observations.items():
        key = view.lower()
        if variant == "fast":
            add(view, "apply_cached", cached, (caches, obs), flops[f"decision_{key}"])
            if subs:
                fn = sub_batched(cached, sub)
                add(view, f"apply_cached {lax_map}", fn, (caches, obs), flops[f"decision_{key}"])
        add(view, "apply", apply, (obs,), flops[f"apply_{key}"])
        if subs:
            add(view, f"apply {lax_map}", sub_batched(apply, sub), (obs,), flops[f"apply_{key}"])
    return rows


def _pg_loss(logits, values, traj):
    """REINFORCE with the value as baseline + the squared value error, over live
    decisions: the library's losses (`jaxvrp.train.losses`), undiscounted, unnormalised."""
    from jaxvrp.train import losses

    returns = losses.reward_to_go(traj.reward, traj.valid)
    adv = losses.advantages(returns, values, traj.valid)
    log_prob = losses.chosen_log_prob(logits, traj.info["slot"])
    pg, _ = losses.policy_gradient_loss(log_prob, adv, traj.valid)
    value, _ = losses.value_loss(values, returns, traj.valid)
    return pg + value


def training_row(variant, width, batch, repeats, budget) -> dict:
    """Rollouts (PO and FO acting view) and the stage-1 / stage-2 forward + backward."""
    import jax
    import jax.numpy as jnp

    from jaxvrp import VRPTW, EnvConfig, PolicyModel, batch_reset, make_sampling_policy, rollout

    config = EnvConfig(num_customers=N, num_vehicles=M, max_k2=PO_K2)
    env = VRPTW(config)
    model = PolicyModel.create(_model_config(variant, width), config)
    params = model.init(jax.random.key(1))
    state, ts = batch_reset(env, jax.random.key(2), batch, K1, PO_K2)

    def run(view):
        def go(params, key, state, ts):
            policy = make_sampling_policy(model, params, view=view, record_logits=False)
            _, _, traj = rollout(
                env,
                policy,
                key,
                state,
                ts,
                carry=policy.init_carry(state),
                record_observations=view == "po",
                record_full_observations=True,
            )
            return traj

        return go

    def stage2(params, instances, traj):
        logits, values = model.apply_batch(
            params, instances, traj.observation, traj.valid, traj.full_observation
        )
        return _pg_loss(logits, values, traj)

    def expert(params, instances, traj):  # the frozen expert's logits on the FO view
        return model.apply_batch(params, instances, traj.full_observation, traj.valid)[0]

    def stage1(params, instances, traj):
        logits, values = model.apply_batch(params, instances, traj.full_observation, traj.valid)
        return _pg_loss(logits, values, traj)

    def grad_norm(grads):
        return float(jnp.sqrt(sum(jnp.sum(g * g) for g in jax.tree.leaves(grads))))

    out = {"variant": variant, "width": width, "batch": batch}
    for view, loss, name in (("po", stage2, "stage2"), ("fo", stage1, "stage1")):
        key = jax.random.key(3)
        roll = bench(run(view), params, key, state, ts, repeats=repeats, budget_s=budget)
        traj = roll["out"]
        live = traj.valid.sum(1)
        steps = traj.valid.shape[1]
        chunks = [bool(traj.valid[:, i : i + CHUNK].any()) for i in range(0, steps, CHUNK)]
        step = jax.value_and_grad(loss)
        r = bench(step, params, state.instance, traj, repeats=repeats, budget_s=budget)
        value, grads = r["out"]
        if name == "stage2":
            e = bench(expert, params, state.instance, traj, repeats=repeats, budget_s=budget)
            out["expert_s"], out["expert_compile_s"] = e["best_s"], e["compile_s"]
            extra = e["best_s"]
        else:
            extra = 0.0
        prefix = "rollout_po" if view == "po" else "rollout_fo"
        out.update(
            {
                f"{prefix}_s": roll["best_s"],
                f"{prefix}_compile_s": roll["compile_s"],
                f"{prefix}_live_decisions_per_instance": float(live.mean()),
                f"{prefix}_max_decisions": int(live.max()),
                f"{prefix}_live_chunks": f"{sum(chunks)}/{len(chunks)}",
                f"{prefix}_decisions_per_s": float(live.sum()) / roll["best_s"],
                f"{name}_s": r["best_s"],
                f"{name}_first_run_s": r["first_run_s"],
                f"{name}_compile_s": r["compile_s"],
                f"{name}_loss": float(value),
                f"{name}_grad_norm": grad_norm(grads),
                f"{name}_instances_per_s": batch / r["best_s"],
                f"{name}_instances_per_s_with_rollout": batch
                / (roll["best_s"] + extra + r["best_s"]),
            }
        )
        _log(
            f"train {variant} {width} B={batch} {name}: rollout {roll['best_s']:.2f}s "
            f"(compile {roll['compile_s']:.1f}), fwd+bwd {r['best_s']:.2f}s "
            f"(compile {r['compile_s']:.1f})"
        )
        del traj, grads, roll, r
    out["scan_length"] = config.max_steps
    out["live_decisions_per_instance"] = out["rollout_po_live_decisions_per_instance"]
    return out


def sampling(batch: int, repeats: int) -> dict:
    """Microseconds per batch of `vmap(sample_slot)` and `vmap(jax.random.categorical)` on
    [B, 51] logits, about half the slots masked (slot 0, the depot, always valid): one
    jitted call per batch (back to back, so dispatch overlaps), and inside a 64-step
    `lax.scan` over fresh keys (no dispatch)."""
    import jax
    import jax.numpy as jnp

    from jaxvrp.policy.model import sample_slot

    slots, steps, inner = N + 1, 64, 200
    k_logits, k_mask, k_draw = jax.random.split(jax.random.key(4), 3)
    logits = jax.random.normal(k_logits, (batch, slots), jnp.float32)
    mask = jax.random.bernoulli(k_mask, 0.5, (batch, slots)).at[:, 0].set(True)
    logits = jnp.where(mask, logits, jnp.finfo(jnp.float32).min)
    keys = jax.random.split(k_draw, steps * batch).reshape(steps, batch)
    out = {"batch": batch, "slots": slots, "masked_fraction": float(1 - mask.mean())}
    for name, draw in (("sample_slot", sample_slot), ("categorical", jax.random.categorical)):
        batched = jax.vmap(draw)
        _, best, drawn = timed(jax.jit(batched), keys[0], logits, repeats=repeats, inner=inner)

        def scan(keys, logits, batched=batched):
            return jax.lax.scan(lambda c, k: (c, batched(k, logits)), 0, keys)[1]

        _, best_scan, drawn_scan = timed(jax.jit(scan), keys, logits, repeats=repeats)
        picked = jnp.take_along_axis(mask, drawn_scan.T, axis=1)
        out[name] = {
            "us_per_batch_call": 1e6 * best,
            "us_per_batch_in_scan": 1e6 * best_scan / steps,
            "masked_slots_drawn": int(jnp.sum(~picked)),
        }
        del drawn
    out["speedup_call"] = (
        out["categorical"]["us_per_batch_call"] / (out["sample_slot"]["us_per_batch_call"])
    )
    out["speedup_in_scan"] = (
        out["categorical"]["us_per_batch_in_scan"] / (out["sample_slot"]["us_per_batch_in_scan"])
    )
    return out


class HostLoad:
    """CPU time the rest of the host uses while a phase runs, from /proc/stat (all
    processes) less this process's own CPU time: the contention behind a figure."""

    def __init__(self):
        self.start = self._snapshot()

    @staticmethod
    def _snapshot() -> tuple[float, float, float] | None:
        try:
            ticks = [int(x) for x in Path("/proc/stat").read_text().split("\n")[0].split()[1:9]]
        except (OSError, ValueError):
            return None
        busy = (sum(ticks) - ticks[3] - ticks[4]) / os.sysconf("SC_CLK_TCK")  # less idle, iowait
        own = os.times()
        return busy, own.user + own.system, time.perf_counter()

    def phase(self) -> dict:
        """Wall seconds and the mean number of cores other processes kept busy since the
        previous call."""
        now = self._snapshot()
        if now is None or self.start is None:
            return {"wall_s": None, "other_cores": None}
        wall = now[2] - self.start[2]
        other = (now[0] - self.start[0]) - (now[1] - self.start[1])
        self.start = now
        return {"wall_s": wall, "other_cores": max(other, 0.0) / max(wall, 1e-9)}


def worker(setup: str, args) -> dict:
    """Everything, in this process (its core setup fixed at start). The matmul peak is
    measured first and again last; the better of the two is the peak."""
    load = HostLoad()
    phases = {}
    _log("matmul peak ...")
    peak_first = best_matmul_peak(args.peak_sizes, max(args.repeats, 3))
    phases["peak_first"] = load.phase()
    _log(f"peak {peak_first['gflops']:.1f} GFLOP/s at n={peak_first['size']}")

    _, state, observations = live_observations(args.batch)
    forward = []
    for variant in VARIANTS:
        for width in filter(lambda w: _applies(variant, w), args.widths):
            forward += forward_rows(
                variant,
                width,
                state,
                observations,
                args.batch,
                args.sub_batch,
                args.repeats,
                args.budget_s,
            )
    phases["forward"] = load.phase()
    del state, observations

    training = []
    for variant in VARIANTS:
        batch = args.train_batch if variant == "fast" else args.train_batch_transformer
        for width in filter(lambda w: _applies(variant, w), args.train_widths):
            training.append(training_row(variant, width, batch, args.repeats, args.budget_s))
    phases["training"] = load.phase()

    samp = sampling(args.batch, max(args.repeats, 3))
    phases["sampling"] = load.phase()
    peak_last = best_matmul_peak(args.peak_sizes, max(args.repeats, 3))
    phases["peak_last"] = load.phase()
    peak = max(peak_first, peak_last, key=lambda p: p["gflops"])
    peak = {**peak, "first": peak_first, "last": peak_last}
    for row in forward:
        row["pct_peak"] = 100 * row["gflops"] / peak["gflops"]
    return {
        "setup": setup,
        "machine": machine_info(),
        "peak": peak,
        "forward": forward,
        "training": training,
        "sampling": samp,
        "phases": phases,
    }


def _best_lines(forward: list[dict]) -> list[str]:
    """Whole batch against lax.map sub-batches, per variant, width, view and function."""
    lines = []
    whole = {
        (r["variant"], r["width"], r["view"], r["mode"]): r
        for r in forward
        if "lax.map" not in r["mode"]
    }
    for r in forward:
        if "lax.map" not in r["mode"]:
            continue
        fn = r["mode"].split(" lax.map")[0]
        w = whole.get((r["variant"], r["width"], r["view"], fn))
        if w is None:
            continue
        ratio = r["decisions_per_s"] / w["decisions_per_s"]
        best = r["mode"] if ratio > 1 else f"{fn} (whole batch)"
        lines.append(
            f"- {r['variant']} {r['width']} {r['view']} `{fn}`: {r['mode'].split(' ', 1)[1]} "
            f"sub-batches x{ratio:.2f} the whole batch's rate; best: {best}"
        )
    return lines


def render(results: dict, args) -> str:
    """The markdown report of one setup's results."""
    machine, peak = results["machine"], results["peak"]

    def sizes(p):
        return ", ".join(f"n={n}: {v:.1f}" for n, v in sorted(p["by_size"].items()))

    loads = {k: v["other_cores"] for k, v in results["phases"].items()}
    load_text = ", ".join(f"{k} {v:.2f}" for k, v in loads.items() if v is not None)
    busy = [k for k, v in loads.items() if v is not None and v > 0.2]
    header = (
        f"## Setup {results['setup']}\n\n"
        f"CPU: {machine['cpu']} ({machine['cpu_count']} cores), jax {machine['jax']} on "
        f"{machine['backend']}. N={N}, M={M}.\n"
        f"Matmul peak (jit(a @ b), float32, best of repeats, measured first and last in the "
        f"same run as the models; the better is the peak): **{peak['gflops']:.1f} GFLOP/s** "
        f"(n={peak['size']}; first: {sizes(peak['first'])}; last: {sizes(peak['last'])} "
        "GFLOP/s).\n"
        f"Cores kept busy by other processes on the host, per phase: {load_text or 'n/a'}"
        + (
            f". **Contended** ({', '.join(busy)}): those figures are low by up to that share."
            if busy
            else "."
        )
    )
    fwd_cols = {
        "variant": "variant",
        "width": "width",
        "view": "view",
        "mode": "mode",
        "params": "params",
        "mflop_per_decision": "MFLOP/decision",
        "episode_mflop": "episode MFLOP",
        "kb_per_decision": "kB moved/decision",
        "kernels": "kernels",
        "decisions_per_s": "decisions/s",
        "gflops": "GFLOP/s",
        "pct_peak": "% of peak",
        "compile_s": "compile s",
    }
    fwd_table = markdown_table(
        list(fwd_cols.values()),
        [["-" if r[k] is None else r[k] for k in fwd_cols] for r in results["forward"]],
    )
    fwd_text = (
        f"### Forward, batch {args.batch}\n\n"
        "Observations of live states (reset + "
        f"{WARM_STEPS} earliest-due-feasible steps). PO: k1=9, k2=20; FO: "
        "`env.observe_full`, K2=50. `apply_cached` is the rollout's per-decision cost "
        "(`fast`), after `init_cache` once per episode (its row: MFLOP and rate per "
        f"episode). `lax.map {args.sub_batch}`: the same vmapped call over sub-batches of "
        f"{args.sub_batch}. "
        "MFLOP/decision from `jaxvrp.policy.cost.policy_flops` (XLA cost analysis of one "
        "decision); GFLOP/s = MFLOP/decision x decisions/s. kB moved/decision: the bytes "
        "the batched program's kernels read and write (XLA's count; a fused kernel's inputs "
        "and outputs), per decision; kernels: its top-level operations (on a GPU, one launch "
        "each; `benchmarks/roofline.py` has them per training iteration).\n\n"
        f"{fwd_table}\n\n" + "\n".join(_best_lines(results["forward"]))
    )
    top = max(results["forward"], key=lambda r: r["pct_peak"])
    if top["pct_peak"] > 100:
        fwd_text += (
            f"\n\nAbove 100% ({top['variant']} {top['width']} {top['view']} {top['mode']}: "
            f"{top['pct_peak']:.0f}%): the `jit(a @ b)` reference is what XLA's matmul "
            "reaches on this host in this run, not the CPU's theoretical peak, and XLA's "
            "FLOP count includes the elementwise work."
        )

    def pair(r, a, b):
        return f"{r[a]:.1f} / {r[b]:.1f}"

    train_rows = [
        [
            r["variant"],
            r["width"],
            r["batch"],
            pair(
                r,
                "rollout_po_live_decisions_per_instance",
                "rollout_fo_live_decisions_per_instance",
            ),
            r["rollout_po_s"],
            r["rollout_fo_s"],
            r["stage1_s"],
            r["stage2_s"],
            r["expert_s"],
            r["stage2_instances_per_s"],
            r["stage2_instances_per_s_with_rollout"],
            pair(r, "rollout_po_compile_s", "rollout_fo_compile_s"),
            pair(r, "stage1_compile_s", "stage2_compile_s"),
        ]
        for r in results["training"]
    ]
    train_table = markdown_table(
        [
            "variant",
            "width",
            "batch",
            "live decisions/inst (PO / FO rollout)",
            "rollout s (PO)",
            "rollout s (FO)",
            "stage-1 fwd+bwd s",
            "stage-2 fwd+bwd s",
            "expert fwd s",
            "inst/s fwd+bwd (stage 2)",
            "inst/s incl. rollout (stage 2)",
            "rollout compile s (PO / FO)",
            "fwd+bwd compile s (s1 / s2)",
        ],
        train_rows,
    )
    scan = results["training"][0]["scan_length"] if results["training"] else "-"
    train_text = (
        "### Training path (PO env, k1=9, k2=20)\n\n"
        f"Rollout = jitted `rollout` of `make_sampling_policy` (scan length {scan}), from "
        "`batch_reset`; the PO rollout records PO and FO observations (for stage 2), the FO "
        "rollout acts on the FO view (for stage 1). fwd+bwd = `jit(value_and_grad(loss))` "
        "through `apply_batch`: stage 2 = PO logits + FO (critic) values in one pass "
        "(`critic_observations`), stage 1 = FO logits and values. expert fwd = the frozen "
        "expert's FO logits for stage 2's divergence (`apply_batch`, no gradient). inst/s "
        "incl. rollout = B / (PO rollout s + expert fwd s + stage-2 s): one stage-2 "
        "iteration. `transformer` at batch "
        f"{args.train_batch_transformer}, `fast` at {args.train_batch}: per-instance "
        "rates compare, batch totals do not."
    )
    train_text += f"\n\n{train_table}"
    s = results["sampling"]
    samp_text = (
        f"### Sampling, batch {s['batch']} x {s['slots']} logits, "
        f"{100 * s['masked_fraction']:.0f}% masked\n\n"
        f"`vmap(sample_slot)`: {s['sample_slot']['us_per_batch_call']:.1f} us per jitted "
        f"call, {s['sample_slot']['us_per_batch_in_scan']:.1f} us per batch inside a scan; "
        f"`vmap(jax.random.categorical)`: {s['categorical']['us_per_batch_call']:.1f} us / "
        f"{s['categorical']['us_per_batch_in_scan']:.1f} us (x{s['speedup_call']:.2f} / "
        f"x{s['speedup_in_scan']:.2f}). Masked slots drawn: "
        f"{s['sample_slot']['masked_slots_drawn']} / {s['categorical']['masked_slots_drawn']}."
    )
    return "\n\n".join([header, fwd_text, train_text, samp_text])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--worker", choices=list(SETUPS), help=argparse.SUPPRESS)
    parser.add_argument("--batch", type=int, default=512, help="forward and sampling batch")
    parser.add_argument("--train-batch", type=int, default=None, help="fast (default: --batch)")
    parser.add_argument("--train-batch-transformer", type=int, default=64)
    parser.add_argument("--widths", nargs="+", default=list(WIDTHS), choices=WIDTHS)
    parser.add_argument("--train-widths", nargs="+", default=list(WIDTHS), choices=WIDTHS)
    parser.add_argument("--sub-batch", type=int, default=32, help="lax.map sub-batch size")
    parser.add_argument("--peak-sizes", type=int, nargs="+", default=[2048, 4096])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--budget-s", type=float, default=6.0, help="timing budget per call")
    parser.add_argument("--setups", nargs="+", default=["2-threads"], choices=list(SETUPS))
    parser.add_argument("--quick", action="store_true", help="batch 128, small width only")
    parser.add_argument("--out", type=Path, default=None, help="results folder")
    args = parser.parse_args()
    if args.quick:
        args.batch = min(args.batch, 128)
        args.train_batch_transformer = min(args.train_batch_transformer, 16)
        args.widths = args.train_widths = ["small"]
        args.peak_sizes = args.peak_sizes[:1]
        args.repeats = min(args.repeats, 2)
        args.budget_s = min(args.budget_s, 2.0)
    if args.train_batch is None:
        args.train_batch = args.batch

    if args.worker:
        print(json.dumps(worker(args.worker, args)))
        return

    extra = [
        "--batch",
        str(args.batch),
        "--train-batch",
        str(args.train_batch),
        "--train-batch-transformer",
        str(args.train_batch_transformer),
        "--widths",
        *args.widths,
        "--train-widths",
        *args.train_widths,
        "--sub-batch",
        str(args.sub_batch),
        "--peak-sizes",
        *map(str, args.peak_sizes),
        "--repeats",
        str(args.repeats),
        "--budget-s",
        str(args.budget_s),
    ]
    t_start = time.perf_counter()
    results, texts = {}, []
    for setup in args.setups:
        print(f"[policy_throughput] measuring setup {setup} ...", flush=True)
        t0 = time.perf_counter()
        results[setup] = run_worker(__file__, setup, extra)
        results[setup]["worker_s"] = time.perf_counter() - t0
        texts.append(render(results[setup], args))
    total = time.perf_counter() - t_start
    text = "\n\n".join(texts) + f"\n\nTotal benchmark time: {total / 60:.1f} min."
    payload = {
        "setups": results,
        "machines": {k: v["machine"] for k, v in results.items()},
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "total_s": total,
    }
    path = write_results("policy_throughput", payload, text, args.out)
    print(text)
    print(f"\nwrote {path} and {path.with_suffix('.md')}")


if __name__ == "__main__":
    main()
