"""The largest training batch that fits on the device this runs on, per stage.

For each stage, the training chunk the trainer runs (`Stage.jit_chunk`: one iteration,
the state donated) is compiled at two batch sizes; XLA's memory analysis of each
compiled program gives its peak (arguments + outputs - aliased donations + temporaries),
nearly affine in the batch, and secant then false-position steps from the two points
(each a compile, aimed a little under the budget) find the largest batch (a multiple of
64) whose peak fits the device's memory (a GPU's `bytes_limit`, less `--headroom`; on
CPU the host's available memory). With `--verify`
(the default on a GPU) one iteration is run at it: an out-of-memory error halves the
batch until one runs.

    python benchmarks/largest_batch.py [--stages expert macopo mapg] [--model default|cpu]

Writes largest_batch.json and largest_batch.md (under results/ by default).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, machine_info, markdown_table, write_results

N, M, PO_K2 = 50, 10, 20


def _log(msg: str) -> None:
    print(f"[largest_batch] {msg}", file=sys.stderr, flush=True)


def device_memory() -> tuple[int, str]:
    """(bytes the program may use, where the figure comes from)."""
    import jax

    dev = jax.devices()[0]
    stats = dev.memory_stats() if hasattr(dev, "memory_stats") else None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"]), f"{dev.device_kind} bytes_limit"
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable"):
            return int(line.split()[1]) * 1024, "host MemAvailable"
    raise RuntimeError("no memory figure for this device")


def build(stage_name: str, model_name: str, batch: int):
    """(stage, state, expert params) of a fresh run at `batch`."""
    import jax

    from jaxvrp import ModelConfig
    from jaxvrp.train import TrainConfig
    from jaxvrp.train.stages import Stage

    def config(stage):
        base = TrainConfig.preset("cpu" if model_name == "cpu" else "paper", stage)
        model = base.model if model_name == "cpu" else ModelConfig()
        k2 = None if stage == "expert" else (PO_K2, PO_K2)
        return TrainConfig(**{**base.__dict__, "model": model, "batch_size": batch, "k2_range": k2})

    expert = Stage.create(config("expert"))
    stage = Stage.create(config(stage_name), expert.model)
    state = stage.init(jax.random.key(0))
    expert_params = expert.model.init(jax.random.key(1)) if stage_name == "macopo" else None
    return stage, state, expert_params


def peak_bytes(stage_name: str, model_name: str, batch: int):
    """(peak bytes of the compiled training chunk at `batch`, its memory analysis,
    compile seconds, the compiled chunk and its inputs)."""
    stage, state, expert_params = build(stage_name, model_name, batch)
    t0 = time.perf_counter()
    compiled = stage.jit_chunk(donate=True).lower(state, expert_params, 1).compile()
    seconds = time.perf_counter() - t0
    m = compiled.memory_analysis()
    parts = {
        k: int(getattr(m, k, 0) or 0)
        for k in ("argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes",
                  "temp_size_in_bytes", "generated_code_size_in_bytes")
    }  # fmt: skip
    peak = (
        parts["argument_size_in_bytes"] + parts["output_size_in_bytes"]
        - parts["alias_size_in_bytes"] + parts["temp_size_in_bytes"]
    )  # fmt: skip
    return peak, parts, seconds, (compiled, state, expert_params)


def runs(call) -> bool:
    """Whether one iteration runs (False on an out-of-memory error)."""
    import jax

    compiled, state, expert_params = call
    try:
        jax.block_until_ready(compiled(state, expert_params))
        return True
    except Exception as e:  # XlaRuntimeError: RESOURCE_EXHAUSTED
        if "RESOURCE_EXHAUSTED" in str(e) or "out of memory" in str(e).lower():
            return False
        raise


def search(
    peak_of, probes, budget: float, tolerance: float, max_steps: int, max_batch: int
) -> list[tuple]:
    """Points `(batch, peak, ...)` from `peak_of(batch)` (a tuple led by the peak).

    The peak is close to affine in the batch but not exactly (XLA's buffer reuse changes
    with the sizes), so each step aims a little under the budget: a secant step from the
    two largest batches while every point fits, then false position between the largest
    batch that fits and the smallest that does not. Batches are multiples of 64.
    """
    points = [(b, *peak_of(b)) for b in probes]
    aim = budget * (1 - tolerance / 2)
    for _ in range(max_steps):
        under = sorted(q for q in points if q[1] <= budget)
        over = sorted(q for q in points if q[1] > budget)
        if under and budget - under[-1][1] < tolerance * budget:
            break
        if under and over:
            lo, hi = under[-1], over[0]
        else:  # extrapolate from the two largest that fit, or the two smallest that do not
            lo, hi = under[-2:] if under else over[:2]
        slope = (hi[1] - lo[1]) / (hi[0] - lo[0]) if hi[0] != lo[0] else 1.0
        target = int(lo[0] + (aim - lo[1]) / max(slope, 1.0)) // 64 * 64
        target = min(target, max_batch, over[0][0] - 64 if over else max_batch)
        if target < 64 or target in [q[0] for q in points]:
            break
        points.append((target, *peak_of(target)))
    return points


def measure(stage_name: str, args, limit: int) -> dict:
    budget = limit * (1 - args.headroom)
    compiled = {}

    def peak_of(batch):
        peak, parts, seconds, call = peak_bytes(stage_name, args.model, batch)
        compiled[batch] = (parts, call)
        return peak, seconds

    points = search(peak_of, args.probe, budget, args.tolerance, args.max_steps,
                    args.max_batch)  # fmt: skip
    per_instance = (points[1][1] - points[0][1]) / (points[1][0] - points[0][0])
    fitting = [p for p in points if p[1] <= budget]
    best = max(fitting) if fitting else min(points)
    parts, call = compiled[best[0]]
    row = {
        "stage": stage_name,
        "model": args.model,
        "points": [{"batch": b, "peak_bytes": p, "compile_s": c} for b, p, c in points],
        "bytes_per_instance": per_instance,
        "largest_batch": best[0],
        "peak_bytes_at_largest": best[1],
        "fits_by_analysis": best[1] <= budget,
        "memory_parts_at_largest": parts,
        "verified_by_running": None,
        "capped_by_max_batch": best[0] == args.max_batch,
    }
    if args.verify:
        batch = best[0]
        while not runs(call):
            if batch // 2 < 64:
                raise RuntimeError(f"{stage_name}: not even batch {batch} runs on this device")
            _log(f"{stage_name}: batch {batch} ran out of memory; trying {batch // 2}")
            batch //= 2
            peak, _, _, call = peak_bytes(stage_name, args.model, batch)
            row["peak_bytes_at_largest"] = peak
        row["largest_batch"] = batch
        row["verified_by_running"] = True
    _log(
        f"{stage_name}: {per_instance / 2**20:.2f} MiB per instance (probes), largest batch "
        f"{row['largest_batch']:,} ({best[1] / 2**30:.2f} GiB of {budget / 2**30:.1f} GiB)"
    )
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--stages", nargs="+", default=["expert", "macopo", "mapg"])
    p.add_argument("--model", default="default", choices=["default", "cpu"])
    p.add_argument("--probe", nargs=2, type=int, default=[256, 1024], metavar=("B1", "B2"))
    p.add_argument("--headroom", type=float, default=0.05, help="share of memory left free")
    p.add_argument("--max-batch", type=int, default=1 << 20)
    p.add_argument("--max-steps", type=int, default=4, help="compiles after the probes")
    p.add_argument("--tolerance", type=float, default=0.1, help="stop within this of the budget")
    p.add_argument("--verify", action=argparse.BooleanOptionalAction, default=None,
                   help="run one iteration at the batch found (default: on a GPU)")  # fmt: skip
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args()
    import jax

    if args.verify is None:
        args.verify = jax.default_backend() != "cpu"
    limit, source = device_memory()
    t0 = time.perf_counter()
    rows = [measure(s, args, limit) for s in args.stages]
    facts = machine_info()
    table = markdown_table(
        ["stage", "model", "MiB / instance (probes)", "largest batch", "peak GiB there",
         "checked"],
        [
            [r["stage"], r["model"], r["bytes_per_instance"] / 2**20, r["largest_batch"],
             r["peak_bytes_at_largest"] / 2**30,
             "ran one iteration" if r["verified_by_running"] else "compiled (memory analysis)"]
            for r in rows
        ],
    )  # fmt: skip
    text = (
        f"# Largest training batch on {facts['devices'][0]} ({facts['backend']})\n\n"
        f"N={N}, M={M}, stage 2 at k = (9, {PO_K2}); one iteration per chunk, state donated. "
        f"Memory: {limit / 2**30:.1f} GiB ({source}), {args.headroom:.0%} left free. "
        f"{facts['cpu']}, jax {facts['jax']}. {time.perf_counter() - t0:.0f} s in all.\n\n" + table
    )
    payload = {"machine": facts, "memory_bytes": limit, "memory_source": source, "rows": rows}
    path = write_results("largest_batch", payload, text, args.out)
    print(text)
    print(f"\nwrote {path} and {path.with_suffix('.md')}")


if __name__ == "__main__":
    main()
