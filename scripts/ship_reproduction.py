"""Ships the reproduction's policies with the package (benchmarks/RESULTS.md): each run's
config, run.json and final checkpoint under jaxvrp/policies/NAME, with figures.json
holding the short greedy check a test reproduces and the k-sweep figures the policy
reached (mean reward and 95% CI per set and view, from the sweep's JSON).

    python scripts/ship_reproduction.py RUNS_DIR SWEEP_JSON [--expert cpu-expert]

RUNS_DIR holds cpu-macopo-k1, cpu-mapg-k1, cpu-macopo-k2 and cpu-mapg-k2 (the names
they ship under); in SWEEP_JSON they are labelled macopo-k1, mapg-k1, macopo-k2, mapg-k2
and the expert "FO expert".
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from shipped import ship, write_figures

from jaxvrp.eval import EXPERT
from jaxvrp.train.checkpoint import SHIPPED

NAMES = {"cpu-macopo-k1": "macopo-k1", "cpu-mapg-k1": "mapg-k1",
         "cpu-macopo-k2": "macopo-k2", "cpu-mapg-k2": "mapg-k2"}  # fmt: skip


def figures_of(sweep: dict, label: str, source: str) -> dict:
    by_set: dict[str, dict[str, list[float]]] = {}
    for r in sweep["rows"]:
        if r["method"] == label:
            by_set.setdefault(r["set"], {})[f"k1={r['k1']}, k2={r['k2']}"] = [
                round(r["mean"], 4),
                round(r["ci95"], 4),
            ]
    return {
        "source": source,
        "decoding": "greedy",
        "instances": sweep["settings"]["instances"],
        "seed": sweep["settings"]["seed"],
        "mean_reward_and_ci95": by_set,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", type=Path)
    p.add_argument("sweep", type=Path)
    p.add_argument("--expert", default="cpu-expert", help="shipped name of their FO expert")
    args = p.parse_args()
    sweep = json.loads(args.sweep.read_text())
    for name, label in NAMES.items():
        dest = ship(args.runs / name, name, args.expert, figures_of(sweep, label, str(args.sweep)))
        print(f"shipped {dest}")
    expert = figures_of(sweep, EXPERT, str(args.sweep))
    print(f"figures of {write_figures(SHIPPED / args.expert, expert)}")


if __name__ == "__main__":
    main()
