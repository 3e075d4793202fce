"""A sweep's outputs: JSON (rows, timings, settings), CSV, a Markdown table and plots in
the form of the paper's Figs. 4 and 5 (reward against k1 and against k2, 95% confidence
bands) and of the TV distance against k."""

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
)  # fmt: skip


def method_name(row: dict[str, Any]) -> str:
    """The method as the tables and plots show it: with its decoding where that was a
    choice made with hindsight (best of S on the same realised speeds), so that it never
    stands beside online methods unlabelled."""
    decoding = row.get("decoding", "")
    if decoding.startswith("lookahead"):  # "<base> + lookahead (S scenarios, C candidates)"
        return row["method"] + decoding[len("lookahead") :]
    return f"{row['method']} [{decoding}]" if "hindsight" in decoding else row["method"]


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """One line per row: the reward with its CI, counts, ratios and TV distance."""

    def num(r, key, fmt):
        return format(r[key], fmt) if key in r else ""

    lines = [
        "| set | method | k1 | k2 | reward | 95% CI | served | late | expired "
        "| / expert | / hindsight | TV mean | TV max |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['set']} | {method_name(r)} | {r['k1']} | {r['k2']} | {r['mean']:.2f} "
            f"| +-{r['ci95']:.2f} | {r['served']:.2f} | {r['late']:.2f} | {r['expired']:.2f} "
            f"| {num(r, 'ratio_to_expert', '.3f')} | {num(r, 'fraction_of_hindsight', '.3f')} "
            f"| {num(r, 'tv_mean', '.3f')} | {num(r, 'tv_max', '.3f')} |"
        )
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
                h = np.array([r["ci95"] for r in pts])
                kind = pts[0]["kind"]
                style = "-o" if kind == "policy" else "--"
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
