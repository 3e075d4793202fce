"""Ships the study's policies with the package (benchmarks/RESULTS.md, "Where the room
is"): each run's config, run.json and final checkpoint under jaxvrp/policies/NAME, with
figures.json holding the short greedy check a test reproduces and the figures the policy
reached in the study's sweeps (mean reward and 95% CI per set and view).

    python scripts/ship_scale.py RUNS_DIR SWEEP_JSON [SWEEP_JSON ...] [--only NAME ...]
    python scripts/ship_scale.py --figures-only SWEEP_JSON [...] --only NAME [...]

RUNS_DIR holds the runs of benchmarks/scale_study.sh; in the sweeps they are labelled as
that script's `evaluate` part labels them. With --figures-only the shipped policies stay
as they are and only their figures.json is rewritten from the sweeps (after a re-run of
the study's evaluation), the check recomputed beside.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ship_reproduction import figures_of  # scripts/ship_reproduction.py, beside this file
from shipped import ship, write_figures

from jaxvrp.train.checkpoint import SHIPPED

# shipped name: (run directory in RUNS_DIR, label in the sweeps, shipped name of its expert)
POLICIES = {
    "cpu-expert-m5": ("expert-m5-d64", "fo-n50-m5", None),
    # cpu-expert-m5 trained on at N = 100, M = 10 (scale_study.sh finetune)
    "cpu-expert-n100": ("expert-n100-ft", "fo-n100-m10", None),
    "cpu-mixed-expert": ("expert-mixed", "fo-mixed", None),
    "cpu-mixed-macopo-k2": ("macopo-mixed-k2", "macopo-mixed", "cpu-mixed-expert"),
    # fine-tuned from the two above on n ~ U(20, 1000) (scale_study.sh mixed1k)
    "cpu-mixed1k-expert": ("expert-mixed1k", "fo-mixed1k", None),
    "cpu-mixed1k-macopo-k2": ("macopo-mixed1k-k2", "macopo-mixed1k", "cpu-mixed1k-expert"),
}


def merged_figures(sweeps: list[dict], label: str, sources: list[str]) -> dict:
    """`figures_of` over several sweeps (sets of the same instance count and seed)."""
    parts = [figures_of(s, label, src) for s, src in zip(sweeps, sources, strict=True)]
    by_set: dict = {}
    for p in parts:
        by_set.update(p["mean_reward_and_ci95"])
    return {**parts[0], "source": sources, "mean_reward_and_ci95": by_set}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", type=Path, nargs="?", help="the runs to ship (not with --figures-only)")
    p.add_argument("sweeps", type=Path, nargs="+")
    p.add_argument("--figures-only", action="store_true",
                   help="rewrite the shipped policies' figures.json only")  # fmt: skip
    p.add_argument("--only", nargs="+", choices=sorted(POLICIES), help="ship these alone")
    args = p.parse_args()
    if args.figures_only and args.runs is not None:
        args.sweeps.insert(0, args.runs)  # no RUNS_DIR: the first path is a sweep
    elif args.runs is None:
        p.error("RUNS_DIR is required unless --figures-only")
    sweeps = [json.loads(path.read_text()) for path in args.sweeps]
    sources = [str(path) for path in args.sweeps]
    for name in args.only or POLICIES:
        run, label, expert = POLICIES[name]
        figures = merged_figures(sweeps, label, sources)
        if args.figures_only:
            print(f"wrote {write_figures(SHIPPED / name, figures)}")
        else:
            print(f"shipped {ship(args.runs / run, name, expert, figures)}")


if __name__ == "__main__":
    main()
