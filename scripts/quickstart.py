"""Quickstart: train a small FO expert, then a MACOPO PO policy that sees its 20 nearest
customers, starting from the expert's parameters with a learning rate that decays to 0
(cosine), and compare them with the hand-written heuristics on the same fixed
instances (greedy decoding, 95% confidence intervals). Writes the runs, a results table
and the training plots under --out (default `quickstart/`). It takes about 5 minutes on
a 2-core CPU (the measured run: docs/getting-started.md); rerunning it continues (or
reuses) the runs already there.

    python scripts/quickstart.py [--out DIR] [--expert-iterations N] [--po-iterations N]
        [--instances N] [--seed S]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from jaxvrp import ModelConfig, TrainConfig, make_train
from jaxvrp.cli import enable_compilation_cache
from jaxvrp.eval import View, fixed_instances, load_for, markdown_table, sweep_instances
from jaxvrp.train.plots import plot_runs

PO_K2 = 20
# The cpu preset's recipe with its former width, 32: in a five-minute budget the narrow
# model learns faster (width 64 at 140 / 105 iterations, the same time: FO expert 43.4,
# MACOPO 27.0, against 47.0 and 44.0 here); width 64 wins at the preset's 30 minutes.
QUICK_MODEL = ModelConfig.small(variant="fast", embed_dim=32, ff_dim=64)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("quickstart"))
    parser.add_argument("--expert-iterations", type=int, default=200)
    parser.add_argument("--po-iterations", type=int, default=150)
    parser.add_argument("--instances", type=int, default=1000, help="fixed evaluation set")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    enable_compilation_cache()
    t_start = time.perf_counter()
    out = args.out
    expert_dir, po_dir = out / "expert", out / "macopo-k2-20"

    print(f"[1/3] FO expert: {args.expert_iterations} iterations (width 32)", flush=True)
    expert_cfg = TrainConfig.preset(
        "cpu", "expert", iterations=args.expert_iterations, seed=args.seed, model=QUICK_MODEL
    )
    make_train(expert_cfg).run(expert_dir, resume=True)

    print(f"[2/3] MACOPO PO policy, k2 = {PO_K2}: {args.po_iterations} iterations", flush=True)
    # From the expert's parameters, the step size decaying to 0: the last updates of a
    # short run no longer move the policy at the full step (docs/getting-started.md).
    po_cfg = TrainConfig.preset(
        "cpu",
        "macopo",
        iterations=args.po_iterations,
        k2_range=(PO_K2, PO_K2),
        seed=args.seed + 1,
        model=QUICK_MODEL,
        init_from_expert=True,
        lr_schedule="cosine",
    )
    make_train(po_cfg, expert_dir).run(po_dir, resume=True)

    print(f"[3/3] greedy evaluation on {args.instances} fixed instances", flush=True)
    # The library's sweep (jaxvrp.eval): the FO expert with the full view, the PO policy
    # and the heuristics with k2 = 20 and with the full view, on one fixed instance set.
    env = dataclasses.replace(po_cfg.env, max_k1=None, max_k2=None)
    n, m = env.num_customers, env.num_vehicles
    result = sweep_instances(
        f"N={n} M={m}",
        env,
        fixed_instances(env, args.instances, 12345),
        [load_for(str(po_dir), env, "MACOPO PO policy")],
        load_for(str(expert_dir), env, "FO expert"),
        views=[View("k2", m - 1, PO_K2), View("k2", m - 1, n)],
    )
    rows = result.rows
    text = markdown_table(rows)
    plots = plot_runs([expert_dir, po_dir], out)
    elapsed = time.perf_counter() - t_start
    (out / "results.md").write_text(
        f"Greedy decoding, {args.instances} instances (N={n}, M={m}), seed {args.seed}.\n\n"
        f"{text}\n\nTotal time {elapsed / 60:.1f} min.\n"
    )
    (out / "results.json").write_text(json.dumps({"rows": rows, "seconds": elapsed}, indent=2))
    print()
    print(text)
    print(f"\nruns: {expert_dir}, {po_dir}")
    print(f"results: {out / 'results.md'}; plots: {', '.join(str(p) for p in plots)}")
    print(f"total time: {elapsed / 60:.1f} min")


if __name__ == "__main__":
    sys.exit(main())
