"""Trained runs as the sweep plays them: `load_for` builds a run's policy for another
problem size, `default_expert` finds the FO expert a run was trained against, `same_run`
tells two names of one run from two runs.

A learned policy evaluated on another problem size (trained on N = 50, evaluated on
N = 100) or on a file keeps the feature scales it was trained with (lengths divided by
its training grid size, times by its training horizon), so that a minute means what it
meant in training.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from jaxvrp.env.config import EnvConfig
from jaxvrp.policy.model import PolicyModel
from jaxvrp.train.checkpoint import SHIPPED, load_run, read_config, run_path


@dataclasses.dataclass(frozen=True)
class LoadedPolicy:
    """A trained run ready for evaluation at one problem size."""

    label: str
    model: PolicyModel
    params: Any
    stage: str
    is_expert: bool = False  # the sweep's FO expert itself: no TV distance, no full view


def load_for(run: str, config: EnvConfig, label: str | None = None) -> LoadedPolicy:
    """The policy of `run` (a run directory or shipped name) built for `config`'s
    problem size with full buffers (K1 = M-1, K2 = N), keeping the feature scales of its
    training (see the module docstring)."""
    loaded = load_run(run)
    train_cfg, params = loaded.config, loaded.params
    trained = train_cfg.env
    model_env = dataclasses.replace(
        config,
        max_k1=None,
        max_k2=None,
        horizon=trained.horizon,
        grid_size=trained.grid_size,
        price=trained.price,
    )
    model = PolicyModel.create(train_cfg.model, model_env)
    return LoadedPolicy(label or str(run), model, params, train_cfg.stage)


def same_run(a: str | Path, b: str | Path) -> bool:
    """Whether two run directories or shipped names are one run (the same directory once
    resolved: `run_path`, symbolic links followed)."""
    return run_path(a).resolve() == run_path(b).resolve()


def default_expert(run: str) -> str | None:
    """The FO expert to compare `run` with: itself for an expert run, else the expert
    its stage 2 was trained against (run.json), if that directory or name still exists
    (a policy that ships with jaxvrp by its name, so outputs name it as users do)."""
    path = run_path(run)
    if read_config(path).stage == "expert":
        return str(run)
    info_file = path / "run.json"
    expert = json.loads(info_file.read_text()).get("expert_dir") if info_file.exists() else None
    if expert is None:
        return None
    try:
        found = run_path(expert)
    except ValueError:
        return None
    shipped = found.resolve().parent == SHIPPED and not Path(found.name).exists()
    return found.name if shipped else str(found)  # a name no local folder shadows
