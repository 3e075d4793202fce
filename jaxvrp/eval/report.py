"""A sweep's outputs: JSON (rows, timings, settings), CSV, a Markdown table and plots in
the form of the paper's Figs. 4 and 5 (reward against k1 and against k2, 95% confidence
bands) and of the TV distance against k, and a short summary (`summary_table`).

The full view (k1 = M-1, k2 = N) lies on both axes of the grid: it is evaluated once per
method and its rows in sweep.json / sweep.csv name both axes (each plot shows the point),
but the tables list it once. A row of a single instance (a file's set) has no confidence
interval: its `ci95` stays 0 in sweep.json / sweep.csv (`instances` gives the sample
size; the bands of the plots are then empty) and the tables print "n/a".
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from jaxvrp.eval.results import EXPERT, HINDSIGHT, SweepResult, set_tag

COLUMNS = (
    "set", "N", "M", "method", "kind", "decoding", "axis", "k1", "k2", "mean", "ci95", "served",
    "late",
    "expired", "decisions", "ratio_to_expert", "fraction_of_hindsight", "tv_mean", "tv_max",
    "instances",
)  # fmt: skip


def method_name(row: dict[str, Any]) -> str:
    """The method as the tables and plots show it: with its decoding where that was a
    choice made with hindsight (best of S on the same realised speeds), so that it never
    stands beside online methods unlabelled."""
    decoding = row.get("decoding", "")
    if decoding.startswith("lookahead"):  # "<base> + lookahead (S scenarios, C candidates)"
        return row["method"] + decoding[len("lookahead") :]
    return f"{row['method']} [{decoding}]" if "hindsight" in decoding else row["method"]


def ci_text(row: dict[str, Any]) -> str:
    """The row's 95% CI half-width as the tables print it: "+-h", or "n/a" for a mean
    over fewer than two instances (no interval; its `ci95` is 0)."""
    if row.get("instances", 2) < 2 or row.get("ci95") is None:
        return "n/a"
    return f"+-{row['ci95']:.2f}"


def distinct_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """`rows` with each set, method (and decoding) and view once: the full view's row on
    the k2 axis left out beside its row on the k1 axis (the same evaluation)."""
    seen, out = set(), []
    for r in rows:
        key = (r["set"], r["method"], r.get("decoding"), r["k1"], r["k2"])
        if key not in seen:
            seen.add(key)
            out.append(r)
    return out


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """One line per set, method and view (`distinct_rows`): the reward with its CI
    (`ci_text`), counts, ratios and TV distance."""

    def num(r, key, fmt):
        return format(r[key], fmt) if key in r else ""

    lines = [
        "| set | method | k1 | k2 | reward | 95% CI | served | late | expired "
        "| / expert | / hindsight | TV mean | TV max |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in distinct_rows(rows):
        lines.append(
            f"| {r['set']} | {method_name(r)} | {r['k1']} | {r['k2']} | {r['mean']:.2f} "
            f"| {ci_text(r)} | {r['served']:.2f} | {r['late']:.2f} | {r['expired']:.2f} "
            f"| {num(r, 'ratio_to_expert', '.3f')} | {num(r, 'fraction_of_hindsight', '.3f')} "
            f"| {num(r, 'tv_mean', '.3f')} | {num(r, 'tv_max', '.3f')} |"
        )
    return "\n".join(lines)


def summary_table(rows: list[dict[str, Any]]) -> str:
    """A short Markdown summary of a sweep, one line per set and method (the table to
    read first; `markdown_table` has every view): the method's reward at the full view
    (k1 = M-1, k2 = N; at its widest view, the largest k2 then k1, where the sweep has
    no full view) with its 95% CI (`ci_text`), its ratios to the FO expert and (when the
    sweep has it) to the hindsight reference, and its lowest reward over the other
    views it ran at, with that view."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in distinct_rows(rows):
        groups.setdefault((r["set"], method_name(r)), []).append(r)
    hindsight = any("fraction_of_hindsight" in r for r in rows)
    head = "| set | method | k1 | k2 | reward | 95% CI | / expert |"
    rule = "|---|---|---|---|---|---|---|"
    if hindsight:
        head, rule = head + " / hindsight |", rule + "---|"
    lines = [head + " lowest at another view (k1, k2) |", rule + "---|"]
    for (set_name, name), of_method in groups.items():
        full = [r for r in of_method if (r["k1"], r["k2"]) == (r["M"] - 1, r["N"])]
        main = full[0] if full else max(of_method, key=lambda r: (r["k2"], r["k1"]))
        others = [r for r in of_method if r is not main]
        low = min(others, key=lambda r: r["mean"]) if others else None
        cells = [
            set_name,
            name,
            str(main["k1"]),
            str(main["k2"]),
            f"{main['mean']:.2f}",
            ci_text(main),
            format(main["ratio_to_expert"], ".3f") if "ratio_to_expert" in main else "",
        ]
        if hindsight:
            frac = main.get("fraction_of_hindsight")
            cells.append("" if frac is None else f"{frac:.3f}")
        cells.append("" if low is None else f"{low['mean']:.2f} at ({low['k1']}, {low['k2']})")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_sweep(
    result: SweepResult, out_dir: str | os.PathLike, settings: dict[str, Any]
) -> list[Path]:
    """Writes sweep.json (settings, rows, timings), sweep.csv, sweep.md, rewards.npz
    (every method's per-instance rewards at every view, keyed "set|method|k1|k2", for
    paired comparisons) and the plots into `out_dir`; returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "sweep.json", out / "sweep.csv", out / "sweep.md", out / "rewards.npz"]
    np.savez(
        paths[3],
        **{f"{s}|{m}|{k1}|{k2}": np.asarray(v) for (s, m, k1, k2), v in result.rewards.items()},
    )
    paths[0].write_text(
        json.dumps({"settings": settings, "rows": result.rows, "timings": result.timings}, indent=2)
    )
    with paths[1].open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(result.rows)
    timing_lines = [
        "| set | method | compile s | run s | views | instances |",
        "|---|---|---|---|---|---|",
    ] + [
        f"| {t['set']} | {t['method']} | {t['compile_s']:.1f} | {t['run_s']:.1f} "
        f"| {t['views_run']} | {t['instances']} |"
        for t in result.timings
    ]
    paths[2].write_text(
        f"Settings: `{json.dumps(settings)}`\n\n{markdown_table(result.rows)}\n\n"
        "Timings (compile once per method and set, then every view):\n\n"
        + "\n".join(timing_lines)
        + "\n"
    )
    return paths + plot_sweep(result.rows, out)


def plot_sweep(rows: list[dict[str, Any]], out_dir: str | os.PathLike) -> list[Path]:
    """Per set: reward against k1 (Fig. 4) and against k2 (Fig. 5) with 95% bands for
    every method, the expert and the hindsight reference as horizontal lines; and the
    TV distance (mean, with the max dotted) against k1 and k2. Returns the PNG paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    paths = []
    for set_name in dict.fromkeys(r["set"] for r in rows):
        of_set = [r for r in rows if r["set"] == set_name]
        tag = set_tag(set_name)
        refs = [r for r in of_set if r["method"] in (EXPERT, HINDSIGHT)]
        methods = list(dict.fromkeys(r["method"] for r in of_set if r["axis"] != "full"))
        for axis, figure in (("k1", "fig4"), ("k2", "fig5")):
            fig, ax = plt.subplots(figsize=(6.4, 4.2))
            for method in methods:
                pts = sorted(
                    (r for r in of_set if r["method"] == method and r["axis"] == axis),
                    key=lambda r: r[axis],
                )
                if not pts:
                    continue
                x = np.array([r[axis] for r in pts])
                y = np.array([r["mean"] for r in pts])
                h = np.array([r.get("ci95") or 0.0 for r in pts])  # no interval: 0
                kind = pts[0]["kind"]
                style = "-o" if kind == "policy" else ("--" if len(pts) > 1 else "o")
                name = method_name(pts[0])
                line = ax.plot(x, y, style, ms=3, label=name, lw=1.6 if kind == "policy" else 1)
                ax.fill_between(x, y - h, y + h, color=line[0].get_color(), alpha=0.2)
            for r in refs:
                ax.axhline(
                    r["mean"],
                    ls=":",
                    color="k" if r["method"] == EXPERT else "grey",
                    label=f"{method_name(r)} ({r['mean']:.2f})",
                )
            fixed = "k2 = N" if axis == "k1" else "k1 = M-1"
            ax.set(
                xlabel=axis,
                ylabel="mean total reward",
                title=f"{set_name}: reward against {axis} ({fixed})",
            )
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
            ax.grid(alpha=0.3)
            path = out / f"{figure}_{axis}_{tag}.png"
            fig.tight_layout()
            fig.savefig(path, dpi=120)
            plt.close(fig)
            paths.append(path)
        tv_rows = [r for r in of_set if "tv_mean" in r]
        if tv_rows:
            fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharey=True)
            for ax, axis in zip(axes, ("k1", "k2"), strict=True):
                for method in dict.fromkeys(r["method"] for r in tv_rows):
                    pts = sorted(
                        (r for r in tv_rows if r["method"] == method and r["axis"] == axis),
                        key=lambda r: r[axis],
                    )
                    if not pts:
                        continue
                    x = [r[axis] for r in pts]
                    label = method_name(pts[0])
                    line = ax.plot(x, [r["tv_mean"] for r in pts], "-o", ms=3, label=label)
                    ax.plot(x, [r["tv_max"] for r in pts], ":", color=line[0].get_color())
                ax.set(xlabel=axis, title=f"TV(policy, expert) against {axis}")
                ax.grid(alpha=0.3)
            axes[0].set_ylabel("TV distance (mean; max dotted)")
            if axes[0].get_legend_handles_labels()[0]:
                axes[0].legend(fontsize=7)
            path = out / f"tv_{tag}.png"
            fig.tight_layout()
            fig.savefig(path, dpi=120)
            plt.close(fig)
            paths.append(path)
    return paths
