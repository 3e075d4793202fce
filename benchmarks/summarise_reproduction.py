"""The headline tables of benchmarks/RESULTS.md from the reproduction's sweep JSON files:
per set, reward against k2 (policy 2, Fig. 5) and against k1 (policy 1, Fig. 4) for
MACOPO, MAPG and the heuristics, with the ratio to the FO expert and the TV distance;
the references (FO expert, hindsight); and the paper's checks.

    python benchmarks/summarise_reproduction.py RESULTS_DIR/sweep/sweep.json [...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HEURISTICS = ("earliest_due_feasible", "nearest_feasible", "random")


def cell(r, ratio=False):
    if r is None:
        return ""
    text = f"{r['mean']:.2f} +- {r['ci95']:.2f}"
    if ratio and "ratio_to_expert" in r:
        text += f" ({100 * r['ratio_to_expert']:.1f}%)"
    return text


def tv(r):
    return "" if r is None or "tv_mean" not in r else f"{r['tv_mean']:.3f} / {r['tv_max']:.2f}"


def summarise(rows: list[dict]) -> str:
    out = []
    for set_name in dict.fromkeys(r["set"] for r in rows):
        of_set = [r for r in rows if r["set"] == set_name]

        def get(method, axis, k, of_set=of_set):
            return next((r for r in of_set if r["method"] == method and r["axis"] == axis
                         and r[axis] == k), None)  # fmt: skip

        refs = {r["method"]: r for r in of_set if r["axis"] == "full"}
        expert, hindsight = refs.get("FO expert"), refs.get("hindsight")
        out.append(f"### {set_name}\n")
        line = f"FO expert {cell(expert)}"
        if hindsight and expert and hindsight["mean"] > 0:
            line += (f"; hindsight (PyVRP) {cell(hindsight)}; expert / hindsight "
                     f"{100 * expert['mean'] / hindsight['mean']:.1f}%")  # fmt: skip
        out.append(line + ".\n")
        methods = [m for m in dict.fromkeys(r["method"] for r in of_set if r["kind"] == "policy")]
        for axis, policy_tag in (("k2", "k2"), ("k1", "k1")):
            learned = [m for m in methods if policy_tag in m] or methods
            ks = sorted({r[axis] for r in of_set if r["axis"] == axis})
            head = (
                [axis] + [f"{m} (of FO)" for m in learned] + [f"TV {m} mean / max" for m in learned]
            )
            head += list(HEURISTICS)
            out.append("| " + " | ".join(head) + " |")
            out.append("|" + "---|" * len(head))
            for k in ks:
                cells = [str(k)] + [cell(get(m, axis, k), ratio=True) for m in learned]
                cells += [tv(get(m, axis, k)) for m in learned]
                cells += [cell(get(h, axis, k)) for h in HEURISTICS]
                out.append("| " + " | ".join(cells) + " |")
            out.append("")
    return "\n".join(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sweeps", nargs="+", type=Path)
    args = p.parse_args()
    for path in args.sweeps:
        print(summarise(json.loads(path.read_text())["rows"]))


if __name__ == "__main__":
    main()
