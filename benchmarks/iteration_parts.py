"""Where a stage-2 training iteration's time goes as N grows: MACOPO with the `cpu`
preset's model at N customers and M = N/5 vehicles, k = (9, 20) (k1 clipped to M-1),
batch `--batch`, fresh parameters (the expert's too), one device on both threads: the
setup of benchmarks/size_costs.py's training rows (`fresh_stage`).

Each part is its own jitted program, timed on the same batch of episodes (best of
`--repeats` after a warm-up; compile time apart), per live decision played:

- rollout: `Stage.collect` (the sampling PO rollout, recording observations and states);
- expert: `Stage.expert_log_probs` (the frozen FO expert's forward over the recorded
  states, its logits gathered at the PO nodes);
- loss: `jax.grad(Stage.loss)` (the PO actor and the FO critic, forward and backward);
- actor: the gradient of the PO actor's pass alone (`apply_batch` on the observations,
  no critic view), so that loss - actor is the critic's share.

    python benchmarks/iteration_parts.py [--sizes 50 1000] [--batch 32] [--out DIR]

Writes iteration_parts.{json,md} (results/ by default) and prints the table.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, markdown_table, write_results
from size_costs import fleet, fresh_stage  # the same stage setup as its training rows

PARTS = ("rollout", "expert", "loss", "actor")


def timed(fn, args, repeats: int):
    """(compile s, best run s, output) of `jax.jit(fn)(*args)`."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*args))  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t0)
    return compile_s, best, out


def measure(n: int, batch: int, repeats: int) -> dict:
    stage, state, expert_params = fresh_stage("macopo", n, batch)
    params = state.params
    row = {"N": n, "M": fleet(n)}
    c, s, (states, _, traj) = timed(stage.collect, (params, jax.random.key(1)), repeats)
    row["rollout"] = (c, s)
    decisions = float(traj.valid.sum())
    instances = states.instance
    c, s, (log_mu, _) = timed(stage.expert_log_probs, (expert_params, instances, traj), repeats)
    row["expert"] = (c, s)
    grad = jax.grad(stage.loss, has_aux=True)
    beta1 = jnp.float32(0.5)
    c, s, _ = timed(grad, (params, instances, traj, log_mu, beta1), repeats)
    row["loss"] = (c, s)

    def actor(p):  # the PO actor's pass alone: a scalar of its finite logits
        logits, _ = stage.model.apply_batch(p, instances, traj.observation, traj.valid)
        return jnp.sum(jnp.where(jnp.isfinite(logits), logits, 0.0))

    c, s, _ = timed(jax.grad(actor), (params,), repeats)
    row["actor"] = (c, s)
    row["decisions"] = decisions
    row["us_per_decision"] = {k: row[k][1] / decisions * 1e6 for k in PARTS}
    row["compile_s"] = {k: row[k][0] for k in PARTS}
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", nargs="+", type=int, default=[50, 1000])
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    machine = machine_info()
    rows = []
    for n in args.sizes:
        rows.append(measure(n, args.batch, args.repeats))
        print(f"[iteration_parts] N={n}: {rows[-1]['us_per_decision']}", flush=True)
    body = []
    for r in rows:
        us = r["us_per_decision"]
        total = us["rollout"] + us["expert"] + us["loss"]
        body.append(
            [f"{r['N']:,}", r["M"], int(r["decisions"]), us["rollout"], us["expert"], us["loss"],
             us["actor"], us["loss"] - us["actor"], total]
        )  # fmt: skip
    headers = ["N", "M", "decisions", "rollout us", "expert us", "loss fwd+bwd us",
               "of it the actor us", "the critic (loss - actor) us", "iteration us"]  # fmt: skip
    lead = rows[0]["us_per_decision"]
    lead_total = lead["rollout"] + lead["expert"] + lead["loss"]
    ratios = [
        f"- N = {r['N']:,}: an iteration per decision costs {body[i][-1] / lead_total:.2f}x "
        f"N = {rows[0]['N']}'s"
        for i, r in enumerate(rows[1:], start=1)
    ]
    table = "\n".join(
        [
            f"{machine['cpu']} ({machine['cpu_count']} CPUs), jax {machine['jax']} on "
            f"{machine['backend']}, one device on both threads. MACOPO, `cpu` preset model, "
            f"batch {args.batch}, fresh parameters, k = (9, 20), M = N/5; us per live "
            f"decision, best of {args.repeats} after a warm-up (compile times in the JSON).",
            "",
            markdown_table(headers, body),
            "",
            *ratios,
        ]
    )
    print(table)
    path = write_results("iteration_parts", {"machine": machine, "rows": rows}, table, args.out)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
