"""Training curves from run directories (matplotlib, PNG files).

- `reward.png`: mean episode reward over training instances, one line per run (MACOPO
  against MAPG on one figure: the paper's Fig. 2);
- `beta1.png`: beta1 of the MACOPO runs (Fig. 3);
- `divergence.png`: KL(mu~ || pi), H(mu~ || pi) and the expert's probability mass
  outside the PO action set (MACOPO runs).

Curves are smoothed with a moving average over 1% of a run's iterations (at least 1);
the raw values are in each run's `metrics.jsonl`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from jaxvrp.train.checkpoint import read_config
from jaxvrp.train.run import read_metrics


def smooth(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average (shorter at the start), same length as `y`."""
    if window <= 1 or len(y) == 0:
        return y
    c = np.cumsum(np.insert(np.asarray(y, float), 0, 0.0))
    idx = np.arange(1, len(y) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def _label(run_dir: Path, config) -> str:
    (k1_lo, k1_hi), (k2_lo, k2_hi) = config.ks
    k = lambda lo, hi: str(lo) if lo == hi else f"{lo}-{hi}"  # noqa: E731
    return f"{config.stage} k1={k(k1_lo, k1_hi)} k2={k(k2_lo, k2_hi)} ({run_dir.name})"


def plot_runs(run_dirs: list[str | os.PathLike], out_dir: str | os.PathLike) -> list[Path]:
    """Writes the figures of the runs into `out_dir`; returns their paths. `ValueError`
    if a directory is not a run or has no metrics yet."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = []
    for d in map(Path, run_dirs):
        config = read_config(d)
        rows = read_metrics(d)
        if not rows:
            raise ValueError(f"{d}: no metrics yet ({d / 'metrics.jsonl'})")
        runs.append((d, config, rows))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []

    def series(rows, key):
        x = np.array([r["instances"] for r in rows], float)
        y = np.array([r.get(key, np.nan) for r in rows], float)
        return x, smooth(y, max(1, len(rows) // 100))

    def line_figure(runs, key, ylabel, title, name):
        fig, ax = plt.subplots(figsize=(7, 4.2))
        for d, config, rows in runs:
            ax.plot(*series(rows, key), label=_label(d, config))
        ax.set_xlabel("training instances")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        written.append(out / name)
        fig.savefig(written[-1], dpi=120)
        plt.close(fig)

    reward_label = "mean episode reward (sampled actions)"
    line_figure(
        runs, "reward", reward_label, "Training reward (cf. the paper's Fig. 2)", "reward.png"
    )
    macopo = [r for r in runs if r[1].stage == "macopo"]
    if macopo:
        title = "Divergence weight beta1 (cf. the paper's Fig. 3)"
        line_figure(macopo, "beta1", "beta1", title, "beta1.png")
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
        for d, config, rows in macopo:
            label = _label(d, config)
            (line,) = axes[0].plot(*series(rows, "kl"), label=f"KL, {label}")
            axes[0].plot(
                *series(rows, "cross_entropy"), ls="--", color=line.get_color(), label="H(mu~||pi)"
            )
            axes[0].axhline(config.target_divergence, color=line.get_color(), ls=":", lw=1)
            axes[1].plot(*series(rows, "expert_mass_outside"), label=label)
        axes[0].set_title("Divergence to the expert (dotted: target)")
        axes[0].set_ylabel("nats")
        axes[1].set_title("Expert mass outside the PO action set")
        for ax in axes:
            ax.set_xlabel("training instances")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        fig.tight_layout()
        written.append(out / "divergence.png")
        fig.savefig(written[-1], dpi=120)
        plt.close(fig)
    return written
