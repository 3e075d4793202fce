"""Two training runs side by side at equal training instances: the mean sampled training
reward (`metrics.jsonl`) of each over windows of iterations, and their difference (the
paper's Fig. 2 comparison of MACOPO against MAPG, as a table).

    python scripts/compare_runs.py RUN_A RUN_B [--windows 100 250 500 1000 1500 2000]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from jaxvrp.train import read_metrics


def compare(a: list[dict], b: list[dict], edges: list[int]) -> list[dict]:
    """Rows {first, last, instances, a, b, diff} over the windows (previous edge, edge]
    of iterations both runs reached; the runs must have the same batch size."""
    n = min(len(a), len(b))
    if n and a[0]["instances"] != b[0]["instances"]:
        raise ValueError("the runs have different batch sizes: compare at equal instances")
    rows, lo = [], 0
    for hi in [e for e in edges if e <= n] or [n]:
        if hi <= lo:
            continue
        ra = float(np.mean([r["reward"] for r in a[lo:hi]]))
        rb = float(np.mean([r["reward"] for r in b[lo:hi]]))
        rows.append(
            {
                "first": lo + 1,
                "last": hi,
                "instances": (a[lo]["instances"], a[hi - 1]["instances"]),
                "a": ra,
                "b": rb,
                "diff": ra - rb,
            }
        )
        lo = hi
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_a", type=Path)
    p.add_argument("run_b", type=Path)
    p.add_argument("--windows", type=int, nargs="+", default=[100, 250, 500, 1000, 1500, 2000])
    args = p.parse_args()
    rows = compare(read_metrics(args.run_a), read_metrics(args.run_b), sorted(args.windows))
    print(f"| iterations | instances | {args.run_a.name} | {args.run_b.name} | difference |")
    print("|---|---|---|---|---|")
    for r in rows:
        lo, hi = r["instances"]
        print(
            f"| {r['first']}-{r['last']} | {lo:,}-{hi:,} | {r['a']:.2f} | {r['b']:.2f} "
            f"| {r['diff']:+.2f} |"
        )


if __name__ == "__main__":
    sys.exit(main())
