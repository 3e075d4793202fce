"""The whole evaluation protocol: `k_sweep` of trained runs over generated sets (one per
problem size) or instance files (one set per file), every set swept by
`jaxvrp.eval.sweep.sweep_instances` with the FO expert, the baselines and, when asked
for, the hindsight reference and the rolling-horizon baseline. Every setting is a field
of `SweepConfig`.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.types import Instance
from jaxvrp.eval.config import SweepConfig
from jaxvrp.eval.grid import View, chosen_views, fixed_instances, k_grid
from jaxvrp.eval.results import EXPERT, HINDSIGHT, SweepResult, merge_results, set_tag
from jaxvrp.eval.runs import default_expert, load_for, same_run
from jaxvrp.eval.sweep import sweep_instances
from jaxvrp.train.checkpoint import read_config, run_path


@dataclasses.dataclass(frozen=True)
class _Plan:
    """The runs of one sweep with their labels and expert resolved, and its settings."""

    first: str  # the first run as given: its training distribution makes the sets
    runs: tuple[str, ...]
    labels: tuple[str, ...]
    expert: str | None
    is_expert: tuple[bool, ...]  # per run: it is the expert itself (`same_run`)
    config: SweepConfig
    cache_dir: Path | None


def _plan(runs: Sequence[str | os.PathLike], config: SweepConfig, cache_dir) -> _Plan:
    if isinstance(runs, (str, os.PathLike)) or not runs:
        raise ValueError(f"runs must be a non-empty list of run directories or names; got {runs!r}")
    runs = tuple(str(r) for r in runs)
    labels = runs if config.labels is None else config.labels
    if len(labels) != len(runs):
        raise ValueError(f"labels needs one name per run ({len(runs)}); got {len(labels)}")
    if len(set(labels)) != len(labels) or {EXPERT, HINDSIGHT} & set(labels):
        raise ValueError(
            f"run labels must be distinct and not {EXPERT!r} or {HINDSIGHT!r}; got {list(labels)}"
        )
    for r in runs:
        run_path(r)  # `ValueError` naming a run that does not exist
    expert = config.expert if config.expert is not None else default_expert(runs[0])
    if expert is not None and read_config(run_path(expert)).stage != "expert":
        raise ValueError(
            f"{expert} is a stage {read_config(run_path(expert)).stage!r} run, not an FO expert"
        )
    is_expert = tuple(expert is not None and same_run(r, expert) for r in runs)
    return _Plan(
        runs[0],
        runs,
        tuple(labels),
        expert,
        is_expert,
        config,
        None if cache_dir is None else Path(cache_dir),
    )


def sweep_set(
    plan: _Plan,
    set_name: str,
    env_config: EnvConfig,
    instances: Instance,
    views: Sequence[View],
    hindsight_time: float | None,
) -> SweepResult:
    """One set of a sweep: the runs, the expert, the baselines and (with
    `hindsight_time`) the hindsight reference, cached in `plan.cache_dir`. With
    `buffers` the set's instances are padded into them first."""
    settings = plan.config
    config = env_config
    set_sizes, pad_tag = None, ""
    views = list(views)
    if settings.buffers is not None:
        n_buf, m_buf = settings.buffers
        n, m = config.num_customers, config.num_vehicles
        if n > n_buf or m > m_buf:
            raise ValueError(
                f"buffers (N, M) = {settings.buffers} are smaller than the set {set_name} "
                f"({n} customers, {m} vehicles)"
            )
        from jaxvrp.env.padding import pad_instance

        set_sizes, pad_tag = (n, m), f"_buf{n_buf}-{m_buf}"
        config = dataclasses.replace(config, num_customers=n_buf, num_vehicles=m_buf)
        instances = jax.vmap(lambda i: pad_instance(i, n_buf, m_buf))(instances)
    loaded = [
        dataclasses.replace(load_for(r, config, lab), is_expert=same)
        for r, lab, same in zip(plan.runs, plan.labels, plan.is_expert, strict=True)
    ]
    ref = None if plan.expert is None else load_for(plan.expert, config, EXPERT)
    hs, timings = None, []
    num = int(instances.ready.shape[0])
    if hindsight_time is not None:
        from jaxvrp.eval.hindsight import cached_hindsight_reference

        t0 = time.perf_counter()
        cache = None
        if plan.cache_dir is not None:
            name = (
                f"hindsight_{set_tag(set_name)}{pad_tag}_I{num}_s{settings.seed}"
                f"_t{hindsight_time}.npz"
            )
            cache = plan.cache_dir / name
        hs = cached_hindsight_reference(
            cache, config, instances, hindsight_time, workers=settings.workers,
            progress=settings.progress,
        )  # fmt: skip
        timings.append(
            {"set": set_name, "method": HINDSIGHT, "compile_s": 0.0,
             "run_s": time.perf_counter() - t0, "views_run": 1, "instances": num,
             "solver_s_per_instance": hs["seconds_per_instance"],
             "time_limit_s": hindsight_time, "cached": bool(hs.get("cached", False)),
             "workers": settings.workers,
             "invalid_actions": int(np.sum(hs["invalid"])), "late": int(np.sum(hs["late"])),
             "infeasible_plans": int(np.sum(~np.asarray(hs["feasible"])))}
        )  # fmt: skip
    rolling, rolling_views = None, []
    if settings.rolling_horizon is not None:
        from jaxvrp.eval.rolling import RollingHorizonPolicy

        full = dataclasses.replace(config, max_k1=None, max_k2=None)
        rolling = RollingHorizonPolicy(  # the episode's own view: at (M-1, N) the full one
            full, view="po", time_limit=settings.rolling_horizon,
            max_iterations=settings.rolling_iterations, workers=settings.workers,
        )  # fmt: skip
        n, m = (config.num_customers, config.num_vehicles) if set_sizes is None else set_sizes
        rolling_views = [View("full", m - 1, n)]
        rolling_views += [View("k2", m - 1, k) for k in sorted(set(settings.rolling_k2)) if k < n]
    result = sweep_instances(
        set_name, config, instances, loaded, ref, views=views, samples=settings.samples,
        baselines=settings.baselines, hindsight=hs, seed=settings.seed,
        progress=settings.progress, num_devices=settings.num_devices, rolling=rolling,
        rolling_views=rolling_views, cache_dir=plan.cache_dir, set_sizes=set_sizes,
        lookahead=settings.lookahead,
    )  # fmt: skip
    return SweepResult(result.rows, result.rewards, timings + result.timings)


def _grid(config: SweepConfig, env_config: EnvConfig, where: str) -> list[View]:
    n, m = env_config.num_customers, env_config.num_vehicles
    if config.views is not None:
        return chosen_views(config.views, m, n)
    ks = config.k2_for(n)
    if ks is not None and not ks:
        raise ValueError(f"{where}: no k2 value of the grid is within 1..{n} (N = {n})")
    return k_grid(env_config, ks)


def k_sweep(
    runs: Sequence[str | os.PathLike],
    config: SweepConfig | None = None,
    *,
    cache_dir: str | os.PathLike | None = None,
    env_config: EnvConfig | None = None,
    **fields,
) -> SweepResult:
    """The k-sweep of trained `runs` (run directories or shipped names) under `config`
    (a `SweepConfig`; its fields may also be given, or overridden, as keywords:
    `k_sweep(["cpu-macopo-k2"], sizes=(20,), instances=64)`).

    Generated sets: for each problem size N of `sizes`, `instances` instances of the
    generator (the first run's training distribution, or `env_config`'s, with N
    customers and `vehicles`' fleet) drawn from `seed`, named "N=50, M=10". With
    `files`, one set per file (`jaxvrp.read_instance`, named by its stem), a single
    instance each. Every view of `k_grid` (or `views`), the FO `expert` (default:
    `default_expert` of the first run; it must be a stage-1 run), the heuristics unless
    `baselines` is False, with `hindsight` the PyVRP reference and with
    `rolling_horizon` the rolling-horizon baseline, both kept in (and reused from)
    `cache_dir` when given. A run that is the expert itself (the same directory or
    shipped policy once resolved, `same_run`; e.g. `k_sweep(["cpu-expert"])`, whose
    default expert is itself) is listed once at the full view, as the FO expert (method
    `EXPERT`), and by its own name or label at the other views (the expert playing with
    a restricted view), with no TV distance to itself.
    A run trained on mixed sizes is swept at the fixed sizes asked for. The results do
    not depend on `num_devices` or `buffers` (`sweep_instances`)."""
    config = dataclasses.replace(config or SweepConfig(), **fields)
    plan = _plan(runs, config, cache_dir)
    results = []
    if config.files is not None:
        from jaxvrp.env.instance_files import file_fleet, read_instance

        names = [Path(p).stem for p in config.files]
        if len(set(names)) != len(names):
            raise ValueError(
                f"files must have distinct names (their sets are named by them); got {names}"
            )
        for path, name in zip(config.files, names, strict=True):
            fleet = config.fleet(0, file_fleet(path) or FILE_FLEET)
            cfg, instance = read_instance(
                path, fleet, config.speed_std, jax.random.key(config.seed)
            )
            instances = jax.tree.map(lambda x: x[None], instance)
            grid = _grid(config, cfg, path)
            results.append(sweep_set(plan, name, cfg, instances, grid, config.hindsight_time(0)))
        return merge_results(results)
    base = env_config if env_config is not None else read_config(run_path(plan.first)).env
    for i, size in enumerate(config.sizes):
        cfg = base.at_size(size, config.fleet(i, base.num_vehicles))
        grid = _grid(config, cfg, f"N = {size}")
        instances = fixed_instances(cfg, config.instances, config.seed)
        name = f"N={size}, M={cfg.num_vehicles}"
        results.append(sweep_set(plan, name, cfg, instances, grid, config.hindsight_time(i)))
    return merge_results(results)


# The fleet of a file that states none (and `vehicles` is not given).
FILE_FLEET = 10


def file_sweep(
    runs: Sequence[str | os.PathLike],
    paths: Sequence[str | os.PathLike],
    config: SweepConfig | None = None,
    *,
    cache_dir: str | os.PathLike | None = None,
    **fields,
) -> SweepResult:
    """`k_sweep` on instance files (Solomon or VRPLIB): `k_sweep(runs, config,
    files=paths, ...)`. Each file is one set of a single instance with `vehicles`
    vehicles (default: the fleet the file states, else `FILE_FLEET` = 10; speeds drawn
    from `seed` when `speed_std` > 0); `k2` values above a file's N are left out for it,
    and `views` are clipped per file."""
    return k_sweep(runs, config, cache_dir=cache_dir, files=tuple(paths), **fields)
