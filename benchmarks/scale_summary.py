"""Tables of the study beyond the paper (benchmarks/RESULTS.md) from `jaxvrp evaluate`
output folders (sweep.json and rewards.npz):

    python benchmarks/scale_summary.py table DIR [DIR ...]     # every method at every view
    python benchmarks/scale_summary.py paired DIR A B [--view K1:K2]
        # A - B per instance (paired), mean and 95% CI, per set of DIR
    python benchmarks/scale_summary.py seeds DIR A_TEMPLATE B_TEMPLATE --seeds 1 2 3 [--view K1:K2]
        # the same for A_TEMPLATE.format(seed=s) - B_TEMPLATE.format(seed=s), each seed
        # and all seeds pooled (the mean over seeds of each instance's difference)
    python benchmarks/scale_summary.py speed DIR [DIR ...]
        # per set and method: compile time, run time, decisions per second of the sweep
    python benchmarks/scale_summary.py shipped DIR
        # each method labelled with a shipped policy's name against the figures recorded
        # beside it (figures.json), the same set and view: then, now, the difference and
        # whether now is no worse than then by more than the recorded 95% CI
    python benchmarks/scale_summary.py headline DIR [DIR ...] [--methods A ...]
        [--baseline rolling_horizon] [--views full 99:20]
        # per set and view, the baseline's mean and each method minus it (paired, 95% CI,
        # bold where the whole interval is above zero), and how many cells are
    python benchmarks/scale_summary.py curves RUN [RUN ...] [--windows 10]
        # training runs (their metrics.jsonl): mean training reward in equal windows of
        # instances seen, and the wall time of the training chunks

A view is "K1:K2" as in the rows (k1 = M-1 and k2 = N is the full view, written "full").
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np


def load(folder: Path) -> tuple[list[dict], dict[tuple[str, str, int, int], np.ndarray]]:
    rows = json.loads((folder / "sweep.json").read_text())["rows"]
    with np.load(folder / "rewards.npz", allow_pickle=False) as data:
        rewards = {}
        for name in data.files:
            set_name, method, k1, k2 = name.rsplit("|", 3)
            rewards[(set_name, method, int(k1), int(k2))] = data[name]
    return rows, rewards


def mean_ci(x: np.ndarray) -> tuple[float, float]:
    x = np.asarray(x, float)
    half = 1.96 * x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else float("nan")
    return float(x.mean()), float(half)


def view_of(text: str | None, n: int, m: int) -> tuple[int, int]:
    if text in (None, "full"):
        return m - 1, n
    k1, k2 = (int(v) for v in text.split(":"))
    return min(k1, m - 1), min(k2, n)


def table(folders: list[Path]) -> str:
    lines = []
    for folder in folders:
        rows, _ = load(folder)
        for set_name in dict.fromkeys(r["set"] for r in rows):
            of_set = [r for r in rows if r["set"] == set_name]
            n, m = of_set[0]["N"], of_set[0]["M"]
            head = "| method | view (k1, k2) | reward | 95% CI | served | late | expired |"
            lines += [f"\n{folder}: {set_name}\n", head, "|---|---|---|---|---|---|---|"]
            for r in of_set:
                view = "full" if (r["k1"], r["k2"]) == (m - 1, n) else f"({r['k1']}, {r['k2']})"
                lines.append(
                    f"| {r['method']} | {view} | {r['mean']:.2f} | +-{r['ci95']:.2f} | "
                    f"{r['served']:.2f} | {r['late']:.2f} | {r['expired']:.2f} |"
                )
    return "\n".join(lines)


def paired(folder: Path, a: str, b: str, view: str | None) -> list[str]:
    rows, rewards = load(folder)
    out = []
    for set_name in dict.fromkeys(r["set"] for r in rows):
        r0 = next(r for r in rows if r["set"] == set_name)
        k1, k2 = view_of(view, r0["N"], r0["M"])
        ka, kb = (set_name, a, k1, k2), (set_name, b, k1, k2)
        if ka not in rewards or kb not in rewards:
            continue
        d = rewards[ka] - rewards[kb]
        mean, half = mean_ci(d)
        out.append(
            f"| {set_name} | ({k1}, {k2}) | {a} - {b} | {mean:+.2f} | +-{half:.2f} | {len(d)} |"
        )
    return out


def seeds(folder: Path, a: str, b: str, seed_list: list[int], view: str | None) -> list[str]:
    rows, rewards = load(folder)
    out = []
    for set_name in dict.fromkeys(r["set"] for r in rows):
        r0 = next(r for r in rows if r["set"] == set_name)
        k1, k2 = view_of(view, r0["N"], r0["M"])
        diffs = []
        for s in seed_list:
            ka = (set_name, a.format(seed=s), k1, k2)
            kb = (set_name, b.format(seed=s), k1, k2)
            if ka in rewards and kb in rewards:
                d = rewards[ka] - rewards[kb]
                diffs.append(d)
                mean, half = mean_ci(d)
                out.append(f"| {set_name} | ({k1}, {k2}) | seed {s} | {mean:+.2f} | +-{half:.2f} |")
        if diffs:
            mean, half = mean_ci(np.mean(diffs, axis=0))
            pooled = f"{len(diffs)} seeds pooled"
            out.append(f"| {set_name} | ({k1}, {k2}) | {pooled} | {mean:+.2f} | +-{half:.2f} |")
    return out


def speed(folders: list[Path]) -> str:
    """Decisions per second of each method's sweep: the decisions its episodes took
    (mean per episode x instances, summed over the views it ran) over its run time,
    compile time apart. Methods the sweep reused from a cache (hindsight, rolling
    horizon) report their solver time per instance, or that they were cached, instead."""
    lines = []
    for folder in folders:
        data = json.loads((folder / "sweep.json").read_text())
        lines += [
            f"\n{folder}\n",
            "| set | method | views | instances | compile s | run s | decisions/s |",
            "|---|---|---|---|---|---|---|",
        ]
        for t in data["timings"]:
            rows = [r for r in data["rows"] if r["set"] == t["set"] and r["method"] == t["method"]]
            if "solver_s_per_instance" in t:
                rate = f"{t['solver_s_per_instance']:.3f} s per instance (solver)"
            elif t.get("cached"):
                rate = "cached by an earlier run"
            else:
                decisions = sum(r["decisions"] for r in rows) * t["instances"]
                rate = f"{decisions / t['run_s']:,.0f}" if t["run_s"] > 0 else "n/a"
            lines.append(
                f"| {t['set']} | {t['method']} | {t.get('views_run', len(rows))} | "
                f"{t['instances']} | {t['compile_s']:.1f} | {t['run_s']:.1f} | {rate} |"
            )
    return "\n".join(lines)


def shipped(folder: Path) -> str:
    from jaxvrp.train.checkpoint import SHIPPED, shipped_policies

    rows, _ = load(folder)
    names = set(shipped_policies())
    lines = [
        "| policy | set | view | recorded | 95% CI | now | 95% CI | now - recorded "
        "| not worse beyond CI |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        path = SHIPPED / r["method"] / "figures.json"
        if r["method"] not in names or not path.is_file():
            continue
        evaluation = json.loads(path.read_text()).get("evaluation", {})
        recorded = evaluation.get("mean_reward_and_ci95", {})
        view = f"k1={r['k1']}, k2={r['k2']}"
        if view not in recorded.get(r["set"], {}):
            continue
        mean, ci = recorded[r["set"]][view]
        d = r["mean"] - mean
        lines.append(
            f"| {r['method']} | {r['set']} | ({r['k1']}, {r['k2']}) | {mean:.2f} | +-{ci:.2f} | "
            f"{r['mean']:.2f} | +-{r['ci95']:.2f} | {d:+.2f} | {'yes' if d >= -ci else 'no'} |"
        )
    return "\n".join(lines)


def curves(runs: list[Path], windows: int) -> str:
    """Each run's mean training reward (the sampled episodes of its batches) in equal
    windows of instances seen (the longest run's count split in `windows`), so runs
    compare per instance; and its training wall time: each chunk's instances over its
    measured throughput (the first chunk includes the compile), and the instances over
    the median chunk's throughput (what the run takes with nothing else on the host: a
    chunk paused or slowed by other work is an outlier the median ignores)."""
    table = {}
    for run in runs:
        rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
        seen = np.array([r["instances"] for r in rows], float)
        reward = np.array([r["reward"] for r in rows], float)
        rate = np.array([r["chunk_instances_per_s"] for r in rows], float)
        wall = float(np.sum(np.diff(seen, prepend=0.0) / rate))
        table[run.name] = (seen, reward, wall, seen[-1] / float(np.median(rate)))
    size = max(v[0][-1] for v in table.values())
    edges = [size * b / windows for b in range(windows + 1)]
    head = " | ".join(f"to {edges[b + 1] / 1000:,.0f}k" for b in range(windows))
    lines = [
        f"| run | instances | wall min | at median rate min | {head} |",
        "|---|---|---|---|" + "---|" * windows,
    ]
    for name, (seen, reward, wall, typical) in table.items():
        cells = []
        for lo, hi in itertools.pairwise(edges):
            inside = (seen > lo) & (seen <= hi)
            cells.append(f"{np.mean(reward[inside]):.2f}" if inside.any() else "-")
        lines.append(
            f"| {name} | {seen[-1]:,.0f} | {wall / 60:.1f} | {typical / 60:.1f} | "
            f"{' | '.join(cells)} |"
        )
    return "\n".join(lines)


def headline(folders: list[Path], methods: list[str] | None, baseline: str,
             views: list[str]) -> str:  # fmt: skip
    """Every method minus `baseline`, per set of each folder and per view (paired on the
    set's instances), as one table; a method missing at a cell leaves it blank."""
    cells, lines, ahead, behind, count = [], [], 0, 0, 0
    for folder in folders:
        rows, rewards = load(folder)
        for set_name in dict.fromkeys(r["set"] for r in rows):
            r0 = next(r for r in rows if r["set"] == set_name)
            for view in views:
                k1, k2 = view_of(view, r0["N"], r0["M"])
                if (set_name, baseline, k1, k2) in rewards:
                    cells.append((folder, set_name, k1, k2, r0["N"], r0["M"], rewards))
    if methods is None:
        names = {key[1] for *_, rewards in cells for key in rewards}
        methods = sorted(names - {baseline})
    head = f"| set | view | {baseline} | " + " | ".join(f"{m} - it" for m in methods) + " |"
    lines += [head, "|" + "---|" * (3 + len(methods))]
    for folder, set_name, k1, k2, n, m, rewards in cells:
        base = rewards[(set_name, baseline, k1, k2)]
        mean, half = mean_ci(base)
        view = "full" if (k1, k2) == (m - 1, n) else f"k2 = {k2}"
        row = [f"{set_name} ({folder.name})", view, f"{mean:.2f} +- {half:.2f}"]
        for method in methods:
            key = (set_name, method, k1, k2)
            if key not in rewards:
                row.append("")
                continue
            d_mean, d_half = mean_ci(rewards[key] - base)
            text = f"{d_mean:+.2f} +- {d_half:.2f}"
            count += 1
            if d_mean - d_half > 0:
                ahead, text = ahead + 1, f"**{text}**"
            elif d_mean + d_half < 0:
                behind += 1
            row.append(text)
        lines.append("| " + " | ".join(row) + " |")
    lines.append(
        f"\nOf {count} cells: ahead of {baseline} with the whole 95% interval {ahead}, "
        f"behind with the whole interval {behind}, the interval across zero "
        f"{count - ahead - behind}."
    )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("table")
    t.add_argument("folders", nargs="+", type=Path)
    p = sub.add_parser("paired")
    p.add_argument("folder", type=Path)
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--view")
    s = sub.add_parser("seeds")
    s.add_argument("folder", type=Path)
    s.add_argument("a")
    s.add_argument("b")
    s.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    s.add_argument("--view")
    v = sub.add_parser("speed")
    v.add_argument("folders", nargs="+", type=Path)
    h = sub.add_parser("shipped")
    h.add_argument("folder", type=Path)
    hl = sub.add_parser("headline")
    hl.add_argument("folders", nargs="+", type=Path)
    hl.add_argument("--methods", nargs="+", help="default: every method but the baseline")
    hl.add_argument("--baseline", default="rolling_horizon")
    hl.add_argument("--views", nargs="+", default=["full", "99:20"])
    c = sub.add_parser("curves")
    c.add_argument("runs", nargs="+", type=Path)
    c.add_argument("--windows", type=int, default=10)
    args = parser.parse_args()
    if args.command == "headline":
        print(headline(args.folders, args.methods, args.baseline, args.views))
    elif args.command == "curves":
        print(curves(args.runs, args.windows))
    elif args.command == "shipped":
        print(shipped(args.folder))
    elif args.command == "speed":
        print(speed(args.folders))
    elif args.command == "table":
        print(table(args.folders))
    elif args.command == "paired":
        print("| set | view | difference | mean | 95% CI | instances |\n|---|---|---|---|---|---|")
        print("\n".join(paired(args.folder, args.a, args.b, args.view)))
    else:
        print(f"| set | view | {args.a} - {args.b} | mean | 95% CI |\n|---|---|---|---|---|")
        print("\n".join(seeds(args.folder, args.a, args.b, args.seeds, args.view)))


if __name__ == "__main__":
    main()
