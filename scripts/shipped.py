"""The policies that ship with jaxvrp: a short greedy check recorded beside each one
(`figures.json`), which a test reproduces, and the copy of a run into the package.

The check: 64 instances of the default generator (seed 0), greedy decoding, each
policy at three views, k = (1, N) (policy 1's hardest), (M-1, 20) (policy 2's headline)
and (M-1, N) (the full view); all the shipped policies share one compiled program.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path
from typing import Any

from jaxvrp.eval import View, fixed_instances, load_for, sweep_instances
from jaxvrp.train.checkpoint import (
    CHECKPOINTS,
    CONFIG_FILE,
    RUN_FILE,
    SHIPPED,
    latest_iteration,
    read_config,
    run_path,
    shipped_policies,
)

FIGURES_FILE = "figures.json"
CHECK_INSTANCES = 64
CHECK_SEED = 0


def check_views(num_vehicles: int, num_customers: int) -> list[View]:
    m, n = num_vehicles, num_customers
    return [View("check", 1, n), View("check", m - 1, min(20, n)), View("check", m - 1, n)]


def check_rewards(runs: list[str]) -> dict[str, dict[str, float]]:
    """{run: {"k1=.., k2=..": greedy mean reward}} of the check on `runs` (directories
    or shipped names), each on its own training distribution (mixed sizes included):
    the runs trained on the same distribution share one set and one compiled program
    per model."""
    groups: dict[Any, list[str]] = {}
    for r in runs:
        env = read_config(run_path(r)).env
        groups.setdefault(dataclasses.replace(env, max_k1=None, max_k2=None), []).append(r)
    out: dict[str, dict[str, float]] = {str(r): {} for r in runs}
    for config, members in groups.items():
        instances = fixed_instances(config, CHECK_INSTANCES, CHECK_SEED)
        loaded = [load_for(r, config, str(r)) for r in members]
        views = check_views(config.num_vehicles, config.num_customers)
        result = sweep_instances(
            "check", config, instances, loaded, views=views, baselines=False, progress=False
        )
        for row in result.rows:
            out[row["method"]][f"k1={row['k1']}, k2={row['k2']}"] = row["mean"]
    return out


def recorded_checks() -> dict[str, dict[str, Any]]:
    """{name: the check recorded in its figures.json} for every shipped policy."""
    out = {}
    for name in shipped_policies():
        path = SHIPPED / name / FIGURES_FILE
        if path.is_file():
            out[name] = json.loads(path.read_text())["check"]
    return out


def ship(
    run_dir: str | os.PathLike,
    name: str,
    expert_name: str | None = None,
    evaluation: dict[str, Any] | None = None,
) -> Path:
    """Copies a run (its config, run.json and latest complete checkpoint) into the
    package as `name`, records the check (and `evaluation`, the figures it reached) in
    figures.json, and points the expert a MACOPO run was trained against at the shipped
    `expert_name`."""
    run_dir = Path(run_dir)
    iteration = latest_iteration(run_dir)
    if iteration is None:
        raise ValueError(f"{run_dir}: no complete checkpoint to ship")
    dest = SHIPPED / name
    if dest.exists():
        shutil.rmtree(dest)
    (dest / CHECKPOINTS).mkdir(parents=True)
    shutil.copy2(run_dir / CONFIG_FILE, dest / CONFIG_FILE)
    shutil.copytree(run_dir / CHECKPOINTS / str(iteration), dest / CHECKPOINTS / str(iteration))
    info = json.loads((run_dir / RUN_FILE).read_text())
    if expert_name is not None and info.get("expert_dir") is not None:
        info["expert_dir_trained"] = info["expert_dir"]
        info["expert_dir"] = expert_name
    info["shipped_from"] = str(run_dir.resolve())
    (dest / RUN_FILE).write_text(json.dumps(info, indent=2))
    write_figures(dest, evaluation)
    return dest


def write_figures(policy_dir: str | os.PathLike, evaluation: dict[str, Any] | None = None) -> Path:
    """Computes the check of a shipped policy's directory and writes its figures.json
    (keeping the recorded `evaluation` unless a new one is given)."""
    policy_dir = Path(policy_dir)
    path = policy_dir / FIGURES_FILE
    if evaluation is None and path.is_file():
        evaluation = json.loads(path.read_text()).get("evaluation")
    check = check_rewards([str(policy_dir)])[str(policy_dir)]
    figures = {
        "check": {
            "instances": CHECK_INSTANCES,
            "seed": CHECK_SEED,
            "decoding": "greedy",
            "greedy_mean_reward": check,
        },
        "evaluation": evaluation or {},
    }
    path.write_text(json.dumps(figures, indent=2) + "\n")
    return path
