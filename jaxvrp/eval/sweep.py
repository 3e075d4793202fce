"""The sweep of one set of instances: `sweep_instances` runs every method (trained
policies, the FO expert, the heuristics, the rolling-horizon baseline) at every view of
the k-grid on the same instances and summarises each into a row.

k1 and k2 are per-instance data in the state, so one program per method and problem
size serves the whole grid: it is compiled once (ahead of time, timed apart), kept
across calls (`_PROGRAMS`) and then called for every view. The pieces live beside it:
the grid in `jaxvrp.eval.grid`, the compiled episodes in `jaxvrp.eval.evaluator`, the
TV distance in `jaxvrp.eval.tv`, the rows in `jaxvrp.eval.results`, the whole protocol
over sizes and files in `jaxvrp.eval.protocol`.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from jaxvrp import parallel
from jaxvrp.env.config import EnvConfig
from jaxvrp.env.dynamics import VRPTW
from jaxvrp.env.heuristics import heuristic_policies
from jaxvrp.env.types import Instance
from jaxvrp.eval.evaluator import (
    compared_policy_builder,
    decoding_label,
    make_evaluator,
    model_policy_builder,
)
from jaxvrp.eval.grid import View, k_grid
from jaxvrp.eval.hindsight import fingerprint
from jaxvrp.eval.lookahead import LookaheadPolicy, lookahead_label
from jaxvrp.eval.results import (
    EXPERT,
    HINDSIGHT,
    ROLLING,
    SweepResult,
    add_ratios,
    set_tag,
    summarise,
)
from jaxvrp.eval.runs import LoadedPolicy
from jaxvrp.policy.model import ModelPolicy

# Compiled evaluators by (buffers' config, method, samples, batch, devices, the instances'
# pytree: padded or not): see `sweep_instances`.
_PROGRAMS: dict[tuple, Any] = {}
# Continuations a lookahead's episodes run at once (instances x candidates x scenarios).
LOOKAHEAD_LANES = 4096


def sweep_instances(
    set_name: str,
    config: EnvConfig,
    instances: Instance,
    policies: Sequence[LoadedPolicy],
    expert: LoadedPolicy | None = None,
    *,
    views: Sequence[View] | None = None,
    samples: int = 1,
    baselines: bool = True,
    hindsight: dict[str, np.ndarray] | None = None,
    seed: int = 0,
    progress: bool = True,
    num_devices: int = 1,
    rolling: Any = None,
    rolling_views: Sequence[View] = (),
    cache_dir: str | os.PathLike | None = None,
    set_sizes: tuple[int, int] | None = None,
    lookahead: tuple[int, int | None] | None = None,
) -> SweepResult:
    """The sweep of `policies` (and the expert, the heuristics unless `baselines` is
    False, and a precomputed hindsight result {reward, served, late, expired} [I]) on
    `instances` [I] of `config` at `views` (default `k_grid(config)`). Each method is
    compiled once for the set; `seed` drives sampling (and the random baseline). A view
    (k1, k2) listed twice (the full view on both axes of `k_grid`) is evaluated once per
    method, with a row for each axis (the tables list it once: `jaxvrp.eval.report`).

    `rolling` (a `jaxvrp.eval.rolling.RollingHorizonPolicy`) adds the rolling-horizon
    baseline at `rolling_views` (each re-plan on the episode's own view); its results
    are kept in `cache_dir` when given (one file per view, keyed by the instances, the
    config and the policy's settings) and reused by a rerun, since its solves take
    minutes where every other method takes seconds.

    `set_sizes` (n, m): the instances are padded into `config`'s buffers (N, M) and are
    of size n, m (`jaxvrp.env.padding`); rows then name the set's own sizes. Compiled
    programs are kept across calls (keyed by the buffers, the method and the batch),
    so sets of any sizes padded into the same buffers share them.

    `lookahead` (S, C): `jaxvrp.make_lookahead_policy` with S scenarios and C candidates
    (None: every valid action) over the expert, every policy and (with `baselines`) the
    earliest-due rule, each greedy, at the full view only (a central dispatcher: its
    futures hold the whole known state, whatever its base sees), as methods named
    "<base> + lookahead". Its episodes run `LOOKAHEAD_LANES` continuations at a time
    (instances in chunks: `lax.map`), so that memory does not grow with S x C x I.

    With `num_devices` > 1 the instances are split over that many devices
    (`jaxvrp.parallel`; the set padded with copies of its last instance to a multiple
    of the count, the copies' results dropped), the parameters replicated. Every
    instance's episode is computed alone and its PRNG key is its own (the rollout
    splits one key by instance), so the results are those of one device, exactly."""
    cfg = dataclasses.replace(config, max_k1=None, max_k2=None)
    env = VRPTW(cfg)
    views = k_grid(cfg) if views is None else list(views)
    num = int(instances.ready.shape[0])
    parallel.check_device_count(num_devices)
    if rolling is not None and num_devices > 1:
        raise ValueError("the rolling-horizon baseline runs on one device (num_devices = 1)")
    n_set, m_set = (cfg.num_customers, cfg.num_vehicles) if set_sizes is None else set_sizes
    if rolling is not None and rolling.view != "po":
        partial = [v for v in rolling_views if (v.k1, v.k2) != (m_set - 1, n_set)]
        if partial:
            raise ValueError(
                "rolling_views below the full view need RollingHorizonPolicy(view='po') "
                f"(each re-plan on the episode's own view); got view={rolling.view!r} at "
                f"{[(v.k1, v.k2) for v in partial]}"
            )
    place, place_batch = (lambda t: t), (lambda t: t)
    if num_devices > 1:
        mesh = parallel.make_mesh(num_devices)
        padded = -(-num // num_devices) * num_devices
        instances = jax.tree.map(
            lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], padded - num, axis=0)]), instances
        )
        place = lambda t: parallel.put_replicated(t, mesh)  # noqa: E731
        place_batch = lambda t: parallel.put_batch(t, mesh)  # noqa: E731
        instances = place_batch(instances)
    batch = int(instances.ready.shape[0])
    n, m = (cfg.num_customers, cfg.num_vehicles) if set_sizes is None else set_sizes
    key = jax.random.key(seed)
    greedy = samples == 1
    # (label, kind, program key, builder, params, views, samples)
    jobs: list[tuple[str, str, Any, Callable, Any, list[View], int]] = []
    if expert is not None:
        jobs.append(
            (
                EXPERT,
                "expert",
                ("fo", expert.model),
                model_policy_builder(expert.model, "fo", greedy),
                expert.params,
                [View("full", m - 1, n)],
                samples,
            )
        )
    for p in policies:
        compare = expert is not None and not p.is_expert  # no TV distance to itself
        if not compare:
            build, params = model_policy_builder(p.model, "po", greedy), p.params
        else:
            build = compared_policy_builder(p.model, expert.model, greedy)
            params = (p.params, expert.params)
        program = ("po", p.model, expert.model if compare else None)
        # the expert itself at the full view is the EXPERT row: its other views only
        own = [v for v in views if (v.k1, v.k2) != (m - 1, n)] if p.is_expert else views
        if own:
            jobs.append((p.label, "policy", program, build, params, own, samples))
    if baselines:  # deterministic except `random`, which samples from `seed`
        for name, h in heuristic_policies(cfg).items():
            jobs.append((name, "baseline", name, lambda _, h=h: h, None, views, 1))
    if lookahead is not None:
        jobs += _lookahead_jobs(env, lookahead, expert, policies, baselines, View("full", m - 1, n))
    if rolling is not None and rolling_views:
        program = (ROLLING, rolling)
        jobs.append((ROLLING, "baseline", program, lambda _: rolling, None, list(rolling_views), 1))

    rows, rewards, timings = [], {}, []
    total = sum(len(job[5]) for job in jobs)
    bar = tqdm(total=total, desc=f"sweep {set_name}", unit="view", disable=not progress)
    key = place(key)
    for label, kind, program, build, params, job_views, job_samples in jobs:
        params = place(params)
        k = place_batch(jnp.zeros((batch,), jnp.int32))
        t0 = time.perf_counter()
        program = (cfg, program, job_samples, batch, num_devices, jax.tree.structure(instances))
        if program not in _PROGRAMS:  # one compile per model and buffers, shared by runs
            chunk = None
            if kind == "lookahead":
                scenarios, candidates = lookahead
                slots = cfg.num_customers + 1  # the buffers' action slots
                lanes = scenarios * (slots if candidates is None else min(candidates, slots))
                chunk = max(1, min(batch // num_devices, LOOKAHEAD_LANES // lanes))
            run = make_evaluator(env, build, job_samples, chunk=chunk)
            _PROGRAMS[program] = jax.jit(run).lower(params, key, instances, k, k).compile()
        compiled = _PROGRAMS[program]
        compile_s = time.perf_counter() - t0
        run_s, done, extra = 0.0, {}, {}
        for view in job_views:
            if (view.k1, view.k2) not in done:
                k1 = place_batch(jnp.full((batch,), view.k1, jnp.int32))
                k2 = place_batch(jnp.full((batch,), view.k2, jnp.int32))
                t0 = time.perf_counter()
                if label == ROLLING:
                    run_view = functools.partial(compiled, params, key, instances, k1, k2)
                    res, extra = _rolling_view(
                        rolling, cfg, cache_dir, set_name, view, instances, run_view
                    )
                else:
                    res = parallel.to_host(compiled(params, key, instances, k1, k2))
                res = {name: v[:num] for name, v in res.items()}
                run_s += time.perf_counter() - t0
                done[(view.k1, view.k2)] = res
            res = done[(view.k1, view.k2)]
            rewards[(set_name, label, view.k1, view.k2)] = res["reward"]
            rows.append(
                {
                    "set": set_name,
                    "N": n,
                    "M": m,
                    "method": label,
                    "kind": kind,
                    "axis": view.axis,
                    "k1": view.k1,
                    "k2": view.k2,
                    "decoding": (
                        lookahead_label(*lookahead)
                        if kind == "lookahead"
                        else decoding_label("rolling" if label == ROLLING else kind, job_samples)
                    ),
                    **summarise(res),
                }
            )
            bar.update(1)
        timings.append(
            {
                "set": set_name,
                "method": label,
                "compile_s": compile_s,
                "run_s": run_s,
                "views_run": len(done),
                "instances": num,
                "program": list(_PROGRAMS).index(program),  # runs of one model share one
                "num_devices": num_devices,
                **extra,
            }
        )
    bar.close()
    if hindsight is not None:
        res = {
            name: np.asarray(hindsight[name]) for name in ("reward", "served", "late", "expired")
        }
        if res["reward"].shape != (num,):
            raise ValueError(
                f"hindsight results must hold one value per instance ({num}); "
                f"got shape {res['reward'].shape}"
            )
        res["decisions"] = np.zeros(num)
        rewards[(set_name, HINDSIGHT, m - 1, n)] = res["reward"]
        row = {
            "set": set_name,
            "N": n,
            "M": m,
            "method": HINDSIGHT,
            "kind": "reference",
            "axis": "full",
            "k1": m - 1,
            "k2": n,
            "decoding": decoding_label("reference", 1),
            **summarise(res),
        }
        del row["decisions"]
        rows.append(row)
    add_ratios(rows)
    return SweepResult(rows, rewards, timings)


def _lookahead_jobs(env, lookahead, expert, policies, baselines, full_view) -> list[tuple]:
    """The sweep's jobs of `lookahead` (S, C) over the expert, the policies and the
    earliest-due rule (see `sweep_instances`)."""
    scenarios, candidates = lookahead

    def over(make_base):
        return lambda params: LookaheadPolicy(env, make_base(params), scenarios, candidates)

    def learned(model, view):
        return over(lambda params: ModelPolicy(model, params, view=view, greedy=True))

    setting = ("lookahead", scenarios, candidates)
    jobs = []
    if expert is not None:
        build = learned(expert.model, "fo")
        jobs.append((f"{EXPERT} + lookahead", "lookahead", (*setting, "fo", expert.model), build,
                     expert.params, [full_view], 1))  # fmt: skip
    for p in policies:
        if p.is_expert and expert is not None:  # the expert's own lookahead is above
            continue
        jobs.append((f"{p.label} + lookahead", "lookahead", (*setting, "po", p.model),
                     learned(p.model, "po"), p.params, [full_view], 1))  # fmt: skip
    if baselines:
        rule = heuristic_policies(env.config)["earliest_due_feasible"]
        jobs.append(("earliest_due_feasible + lookahead", "lookahead", (*setting, "edd"),
                     over(lambda _: rule), None, [full_view], 1))  # fmt: skip
    return jobs


def _rolling_view(rolling, config, cache_dir, set_name, view, instances, compute):
    """The rolling-horizon baseline's per-instance results at one view: from the cache
    in `cache_dir` when it holds this exact run, else `compute()` (then cached). Returns
    them with the timing facts of the solves (re-plans, seconds per re-plan)."""
    from jaxvrp.eval.rolling import replan_stats, reset_replan_stats

    path, key = None, None
    if cache_dir is not None:
        settings = {
            "config": dataclasses.asdict(config),
            "policy": {
                f: getattr(rolling, f) for f in ("view", "time_limit", "max_iterations", "seed")
            },
            "k": [view.k1, view.k2],
        }
        key = fingerprint(instances, settings)
        num = int(instances.ready.shape[0])
        tag = f"{set_tag(set_name)}_I{num}_{rolling.view}_k{view.k1}-{view.k2}"
        name = f"rolling_{tag}_t{rolling.time_limit}.npz"
        path = Path(cache_dir) / name
        if path.exists():
            with np.load(path, allow_pickle=False) as data:
                if "key" in data and str(data["key"]) == key:
                    res = {k: data[k] for k in data.files if k not in ("key", "stats")}
                    stats = data["stats"]
                    return res, {"replans": int(stats[0]), "seconds_per_replan": float(stats[1]),
                                 "time_limit_s": rolling.time_limit, "cached": True}  # fmt: skip
    reset_replan_stats()
    res = parallel.to_host(compute())
    stats = replan_stats()
    extra = {**stats, "time_limit_s": rolling.time_limit, "cached": False}
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        arrays = {k: np.asarray(v) for k, v in res.items()}
        np.savez(tmp, key=np.asarray(key), stats=np.array([stats["replans"],
                 stats["seconds_per_replan"]]), **arrays)  # fmt: skip
        os.replace(tmp, path)
    return res, extra
