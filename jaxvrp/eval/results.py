"""What a sweep gives: `SweepResult` (rows, per-instance rewards, timings), the summary
of one method at one view, and the ratios to the FO expert and the hindsight reference.

Per method and view a row holds the mean total reward with its 95% confidence interval
(`ci95`, the half-width; 0 for a single instance, where there is none: `instances` holds
the sample size and the tables print "n/a"), the mean served / late / expired counts,
the ratio to the FO expert on the same instances, the fraction of the hindsight
reference when there is one, and for a learned PO policy the TV distance to the expert
("mean" over all live decisions of all instances, "max" the largest).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from jaxvrp.eval.stats import mean_ci

# The method names of the reference rows.
EXPERT = "FO expert"
HINDSIGHT = "hindsight"
ROLLING = "rolling_horizon"


@dataclasses.dataclass
class SweepResult:
    """Rows (one per problem set, method and view) and the per-instance rewards behind
    them (`rewards[(set, method, k1, k2)]` [I]), with the timings of each method."""

    rows: list[dict[str, Any]]
    rewards: dict[tuple[str, str, int, int], np.ndarray]
    timings: list[dict[str, Any]]


def summarise(res: dict[str, np.ndarray]) -> dict[str, float]:
    """Row fields of one method at one view from its per-instance results."""
    mean, half = mean_ci(res["reward"])
    row = {
        "mean": mean,
        "ci95": half,
        "served": float(np.mean(res["served"])),
        "late": float(np.mean(res["late"])),
        "expired": float(np.mean(res["expired"])),
        "decisions": float(np.mean(res["decisions"])),
        "instances": int(np.size(res["reward"])),
    }
    if "tv_sum" in res:
        row["tv_mean"] = float(np.sum(res["tv_sum"]) / max(1, np.sum(res["decisions"])))
        row["tv_max"] = float(np.max(res["tv_max"]))
    return row


def add_ratios(rows: list[dict[str, Any]]) -> None:
    """Adds `ratio_to_expert` and `fraction_of_hindsight` (ratios of mean rewards on the
    same instances) to every row of a set that has an expert / hindsight row whose mean
    is positive (a ratio to a reward at or below 0 would read as a share and mean
    nothing; it is left out)."""
    for set_name in {r["set"] for r in rows}:
        of_set = [r for r in rows if r["set"] == set_name]
        refs = {r["method"]: r["mean"] for r in of_set if r["method"] in (EXPERT, HINDSIGHT)}
        for r in of_set:
            if refs.get(EXPERT, 0) > 0:
                r["ratio_to_expert"] = r["mean"] / refs[EXPERT]
            if refs.get(HINDSIGHT, 0) > 0:
                r["fraction_of_hindsight"] = r["mean"] / refs[HINDSIGHT]


def set_tag(set_name: str) -> str:
    """A set's name as a file-name part ("N=50, M=10" -> "N50_M10")."""
    return set_name.replace("=", "").replace(", ", "_").replace(" ", "_").replace("/", "_")


def merge_results(results: list[SweepResult]) -> SweepResult:
    """The results of several sets as one (ratios recomputed per set)."""
    out = SweepResult([], {}, [])
    for r in results:
        out.rows += r.rows
        out.rewards.update(r.rewards)
        out.timings += r.timings
    add_ratios(out.rows)
    return out
