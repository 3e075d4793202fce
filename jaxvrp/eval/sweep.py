"""The k-sweep (SPEC section 6): how much reward a vehicle loses when it sees only its k
nearest neighbours, for trained policies and the baselines, on one fixed set of
instances.

Every method and every view runs on the same instances (common random numbers: the
travel speeds and reveal times are part of an `Instance`, drawn once from the set's
seed). k1 and k2 are per-instance data in the state, so one program per method and
problem size serves the whole grid: it is compiled once (ahead of time, timed apart) and
then called for every view.

Grid (`k_grid`): k1 in 1..M-1 with k2 = N (axis "k1", the paper's Fig. 4), and k2 in a
grid up to N with k1 = M-1 (axis "k2", Fig. 5). The FO expert and the hindsight
reference do not depend on k and are evaluated once per problem size (axis "full").

Per method and view: mean total reward with its 95% confidence interval, mean served /
late / expired counts, the ratio to the FO expert on the same instances, the fraction of
the hindsight reference when one is given, and for a learned PO policy the
total-variation distance between its action distribution and the expert's on the states
it visits (the paper's Theorem 1 quantity): both distributions over node ids 0..N, the
expert's over its full view, so its mass on customers the PO policy cannot see counts.
The PO policy's distribution is its softmax whatever the decoding (greedy decoding picks
its argmax); "mean" is over all live decisions of all instances, "max" the largest.

Decoding is greedy by default; with `samples` S > 1 each instance keeps the best of S
sampled episodes (its served / late / expired from that episode), and the TV distance is
taken over the decisions of all S episodes. The S episodes play the same instance,
travel speeds included (they are instance data), so keeping the best one is a choice
made with hindsight of the realised speeds, not an online decoding: every row says so
in its `decoding` field (`decoding_label`), and the tables and plots beside the
method's name.

A learned policy evaluated on another problem size (trained on N = 50, evaluated on
N = 100) or on a file keeps the feature scales it was trained with (lengths divided by
its training grid size, times by its training horizon), so that a minute means what it
meant in training.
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
from jaxvrp.env.rollout import episode_outcomes, rollout
from jaxvrp.env.types import Instance, State
from jaxvrp.eval.stats import mean_ci
from jaxvrp.policy.model import ModelPolicy, PolicyModel, slot_nodes
from jaxvrp.train.checkpoint import load_run, read_config, run_path

EXPERT = "FO expert"
HINDSIGHT = "hindsight"
ROLLING = "rolling_horizon"


@dataclasses.dataclass(frozen=True)
class View:
    """One point of the grid: `axis` "k1" (k1 varies, k2 = N), "k2" (k2 varies,
    k1 = M-1), "full" (the FO expert and the hindsight reference) or "view" (a view
    asked for by name, outside the grid)."""

    axis: str
    k1: int
    k2: int


def default_k2_values(num_customers: int) -> list[int]:
    """Ten evenly spaced k2 up to N (5, 10, ..., 50 for N = 50; 10, ..., 100 for 100)."""
    return sorted({max(1, round(num_customers * i / 10)) for i in range(1, 11)})


def k_grid(config: EnvConfig, k2_values: Sequence[int] | None = None) -> list[View]:
    """The sweep's views for `config`: k1 = 1..M-1 at k2 = N, then `k2_values` (default
    `default_k2_values(N)`) at k1 = M-1. A k2 outside 1..N raises `ValueError`."""
    m, n = config.num_vehicles, config.num_customers
    k2_values = default_k2_values(n) if k2_values is None else sorted(set(k2_values))
    bad = [k for k in k2_values if not (isinstance(k, (int, np.integer)) and 1 <= k <= n)]
    if bad:
        raise ValueError(f"k2 values must be ints in [1, {n}] (N = {n}); got {bad}")
    return [View("k1", k1, n) for k1 in range(1, m)] + [
        View("k2", m - 1, int(k)) for k in k2_values
    ]


def fixed_instances(config: EnvConfig, num_instances: int, seed: int) -> Instance:
    """`num_instances` instances [I] of `config`'s generator from `seed`: the same set
    for every method and view (and for every call with the same arguments)."""
    if not (isinstance(num_instances, int) and num_instances >= 1):
        raise ValueError(f"num_instances must be an int >= 1; got {num_instances!r}")
    keys = jax.random.split(jax.random.key(seed), num_instances)
    return jax.jit(jax.vmap(VRPTW(config).generate))(keys)


# ------------------------------------------------------------------ TV distance


def node_probabilities(logits: jax.Array, nodes: jax.Array, num_nodes: int) -> jax.Array:
    """[num_nodes]: the distribution softmax(`logits` [S]) moved from action slots onto
    the node ids `nodes` [S] (0 = depot). Masked slots (`finfo.min`) carry exactly 0."""
    probs = jax.nn.softmax(logits)
    return jnp.zeros((num_nodes,), probs.dtype).at[nodes].add(probs)


def tv_distance(p: jax.Array, q: jax.Array) -> jax.Array:
    """Total-variation distance 0.5 * sum |p - q| of two distributions over the last axis."""
    return 0.5 * jnp.sum(jnp.abs(p - q), axis=-1)


@dataclasses.dataclass(frozen=True)
class CompareWithExpert:
    """A rollout policy: acts as `policy` (a PO `ModelPolicy` recording its logits) and
    records, per decision, `tv` [], the TV distance between its distribution and the FO
    expert's over node ids. The expert only watches; it changes no decision."""

    policy: ModelPolicy
    expert: PolicyModel
    expert_params: Any

    def init_carry(self, state: State):
        expert_caches = jax.vmap(self.expert.init_cache, in_axes=(None, 0))(
            self.expert_params, state.instance
        )
        return self.policy.init_carry(state), expert_caches

    def __call__(self, key, state, timestep, carry):
        po_carry, expert_cache = carry
        node, info, po_carry = self.policy(key, state, timestep, po_carry)
        full = VRPTW(self.expert.env_config).observe_full(state)
        expert_logits, _ = self.expert.apply_cached(self.expert_params, expert_cache, full)
        num_nodes = state.status.shape[0] + 1
        p = node_probabilities(info["logits"], info["nodes"], num_nodes)
        q = node_probabilities(expert_logits, slot_nodes(full), num_nodes)
        return node, {"tv": tv_distance(p, q)}, (po_carry, expert_cache)


# ------------------------------------------------------------------ evaluation


def decoding_label(kind: str, samples: int) -> str:
    """How a method chose its actions, as every output labels it: "greedy" (learned
    policies and the expert at S = 1), "best of S (hindsight)" (S > 1: the best of S
    sampled episodes on the same realised speeds, chosen after seeing them), "rule" (the
    heuristics), "online re-planning" (the rolling-horizon baseline) or "clairvoyant"
    (the hindsight reference)."""
    if kind in ("policy", "expert"):
        return "greedy" if samples == 1 else f"best of {samples} (hindsight)"
    return {"baseline": "rule", "rolling": "online re-planning"}.get(kind, "clairvoyant")


def make_evaluator(env: VRPTW, build: Callable[[Any], Any], samples: int = 1) -> Callable:
    """`run(params, key, instances [I], k1 [I], k2 [I]) -> {name: [I]}` (unjitted): the
    episodes on `instances`, with per-instance views, of the rollout policy
    `build(params)` (an object with `__call__` and, if it has a per-episode cache,
    `init_carry`). Parameters are an argument, so runs of one model share a compiled
    program. Keys: those of `episode_outcomes` (reward, served, late, expired,
    decisions, invalid), and tv_sum, tv_max where the policy records `tv`. With
    `samples` S > 1 the best of S episodes per instance (the policy must sample),
    decisions and TV over all S."""
    if not (isinstance(samples, int) and samples >= 1):
        raise ValueError(f"samples must be an int >= 1; got {samples!r}")

    def once(params, key, instances, k1, k2):
        policy = build(params)
        states, timesteps = jax.vmap(env.init)(instances, k1, k2)
        carry = policy.init_carry(states) if hasattr(policy, "init_carry") else None
        final, _, traj = rollout(env, policy, key, states, timesteps, carry)
        out = episode_outcomes(final, traj)
        if isinstance(traj.info, dict) and "tv" in traj.info:
            tv = jnp.where(traj.valid, traj.info["tv"], 0.0)
            out["tv_sum"], out["tv_max"] = tv.sum(-1), tv.max(-1)
        return out

    def run(params, key, instances, k1, k2):
        if samples == 1:
            return once(params, key, instances, k1, k2)
        outs = jax.lax.map(
            lambda k: once(params, k, instances, k1, k2), jax.random.split(key, samples)
        )  # [S, I]
        best = jnp.argmax(outs["reward"], axis=0)  # the first best sample
        res = {
            name: jnp.take_along_axis(outs[name], best[None], axis=0)[0]
            for name in ("reward", "served", "late", "expired")
        }
        res["decisions"] = outs["decisions"].sum(0)
        if "tv_sum" in outs:
            res["tv_sum"], res["tv_max"] = outs["tv_sum"].sum(0), outs["tv_max"].max(0)
        return res

    return run


def model_policy_builder(model: PolicyModel, view: str, greedy: bool) -> Callable:
    """`build(params)` of a `ModelPolicy` (no logits recorded) for `make_evaluator`."""
    return lambda params: ModelPolicy(model, params, view=view, greedy=greedy, record_logits=False)


def compared_policy_builder(model: PolicyModel, expert: PolicyModel, greedy: bool) -> Callable:
    """`build((params, expert_params))` of a PO `ModelPolicy` watched by the expert
    (`CompareWithExpert`) for `make_evaluator`."""

    def build(both):
        params, expert_params = both
        return CompareWithExpert(ModelPolicy(model, params, greedy=greedy), expert, expert_params)

    return build


@dataclasses.dataclass(frozen=True)
class LoadedPolicy:
    """A trained run ready for evaluation at one problem size."""

    label: str
    model: PolicyModel
    params: Any
    stage: str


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


def default_expert(run: str) -> str | None:
    """The FO expert to compare `run` with: itself for an expert run, else the expert
    its stage 2 was trained against (run.json), if that directory or name still exists."""
    import json

    path = run_path(run)
    if read_config(path).stage == "expert":
        return str(run)
    info_file = path / "run.json"
    expert = json.loads(info_file.read_text()).get("expert_dir") if info_file.exists() else None
    if expert is None:
        return None
    try:
        return str(run_path(expert))
    except ValueError:
        return None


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
    }
    if "tv_sum" in res:
        row["tv_mean"] = float(np.sum(res["tv_sum"]) / max(1, np.sum(res["decisions"])))
        row["tv_max"] = float(np.max(res["tv_max"]))
    return row


def chosen_views(views: Sequence[tuple[int, int]], m: int, n: int) -> list[View]:
    """The (k1, k2) pairs `views` as sweep views of a set of n customers and m vehicles:
    k1 clipped to m-1 and k2 to n, duplicates merged, in order."""
    picked = {(min(k1, m - 1), min(k2, n)) for k1, k2 in views}
    return [View("view", k1, k2) for k1, k2 in sorted(picked)]


# Compiled evaluators by (buffers' config, method, samples, batch, devices, the instances'
# pytree: padded or not): see `sweep_instances`.
_PROGRAMS: dict[tuple, Any] = {}


@dataclasses.dataclass
class SweepResult:
    """Rows (one per problem set, method and view) and the per-instance rewards behind
    them (`rewards[(set, method, k1, k2)]` [I]), with the timings of each method."""

    rows: list[dict[str, Any]]
    rewards: dict[tuple[str, str, int, int], np.ndarray]
    timings: list[dict[str, Any]]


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
) -> SweepResult:
    """The sweep of `policies` (and the expert, the heuristics unless `baselines` is
    False, and a precomputed hindsight result {reward, served, late, expired} [I]) on
    `instances` [I] of `config` at `views` (default `k_grid(config)`). Each method is
    compiled once for the set; `seed` drives sampling (and the random baseline).

    `rolling` (a `jaxvrp.eval.rolling.RollingHorizonPolicy`) adds the rolling-horizon
    baseline at `rolling_views` (each re-plan on the episode's own view); its results
    are kept in `cache_dir` when given (one file per view, keyed by the instances, the
    config and the policy's settings) and reused by a rerun, since its solves take
    minutes where every other method takes seconds.

    `set_sizes` (n, m): the instances are padded into `config`'s buffers (N, M) and are
    of size n, m (`jaxvrp.env.padding`); rows then name the set's own sizes. Compiled
    programs are kept across calls (keyed by the buffers, the method and the batch),
    so sets of any sizes padded into the same buffers share them.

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
        if expert is None:
            build, params = model_policy_builder(p.model, "po", greedy), p.params
        else:
            build = compared_policy_builder(p.model, expert.model, greedy)
            params = (p.params, expert.params)
        program = ("po", p.model, None if expert is None else expert.model)
        jobs.append((p.label, "policy", program, build, params, views, samples))
    if baselines:  # deterministic except `random`, which samples from `seed`
        for name, h in heuristic_policies(cfg).items():
            jobs.append((name, "baseline", name, lambda _, h=h: h, None, views, 1))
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
            run = make_evaluator(env, build, job_samples)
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
                    "decoding": decoding_label(
                        "rolling" if label == ROLLING else kind, job_samples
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


def _rolling_view(rolling, config, cache_dir, set_name, view, instances, compute):
    """The rolling-horizon baseline's per-instance results at one view: from the cache
    in `cache_dir` when it holds this exact run, else `compute()` (then cached). Returns
    them with the timing facts of the solves (re-plans, seconds per re-plan)."""
    from jaxvrp.eval.hindsight import fingerprint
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


def set_tag(set_name: str) -> str:
    """A set's name as a file-name part ("N=50, M=10" -> "N50_M10")."""
    return set_name.replace("=", "").replace(", ", "_").replace(" ", "_").replace("/", "_")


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


@dataclasses.dataclass(frozen=True)
class SweepSettings:
    """What every set of a sweep shares (see `k_sweep`)."""

    runs: tuple[str, ...]
    labels: tuple[str, ...]
    expert: str | None
    samples: int = 1
    baselines: bool = True
    hindsight_workers: int = 1
    hindsight_cache: str | os.PathLike | None = None
    seed: int = 12345
    progress: bool = True
    num_devices: int = 1  # devices the instances are split over (`sweep_instances`)
    # The rolling-horizon baseline (`jaxvrp.eval.rolling`): seconds per re-plan (None =
    # not run), at the full view and at k1 = M-1 with each of `rolling_k2`.
    rolling_time: float | None = None
    rolling_k2: tuple[int, ...] = (20,)
    rolling_iterations: int | None = None
    # Pad every set into buffers of (N, M) (`jaxvrp.env.padding`): one compiled program
    # per method for sets of any sizes up to them. None = each set in its own sizes.
    buffers: tuple[int, int] | None = None

    @classmethod
    def create(cls, runs, labels=None, expert=None, **kw) -> SweepSettings:
        if not runs:
            raise ValueError("a sweep needs at least one run")
        labels = [str(r) for r in runs] if labels is None else list(labels)
        if len(labels) != len(runs):
            raise ValueError(f"{len(labels)} labels for {len(runs)} runs")
        if len(set(labels)) != len(labels) or {EXPERT, HINDSIGHT} & set(labels):
            raise ValueError(
                f"run labels must be distinct and not {EXPERT!r} or {HINDSIGHT!r}; got {labels}"
            )
        expert = expert if expert is not None else default_expert(runs[0])
        if expert is not None and read_config(run_path(expert)).stage != "expert":
            raise ValueError(
                f"{expert} is a stage {read_config(run_path(expert)).stage!r} run, not an FO expert"
            )
        return cls(tuple(str(r) for r in runs), tuple(labels), expert, **kw)


def sweep_set(
    settings: SweepSettings,
    set_name: str,
    config: EnvConfig,
    instances: Instance,
    views: Sequence[View],
    hindsight_time: float | None,
) -> SweepResult:
    """One set of a sweep: the runs, the expert, the baselines and (with
    `hindsight_time`) the hindsight reference, cached in `settings.hindsight_cache`.
    With `settings.buffers` the set's instances are padded into them first."""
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
        load_for(r, config, lab) for r, lab in zip(settings.runs, settings.labels, strict=True)
    ]
    ref = None if settings.expert is None else load_for(settings.expert, config, EXPERT)
    hs, timings = None, []
    num = int(instances.ready.shape[0])
    if hindsight_time is not None:
        from jaxvrp.eval.hindsight import cached_hindsight_reference

        t0 = time.perf_counter()
        cache = None
        if settings.hindsight_cache is not None:
            name = (
                f"hindsight_{set_tag(set_name)}{pad_tag}_I{num}_s{settings.seed}"
                f"_t{hindsight_time}.npz"
            )
            cache = Path(settings.hindsight_cache) / name
        hs = cached_hindsight_reference(
            cache, config, instances, hindsight_time, workers=settings.hindsight_workers,
            progress=settings.progress,
        )  # fmt: skip
        timings.append(
            {"set": set_name, "method": HINDSIGHT, "compile_s": 0.0,
             "run_s": time.perf_counter() - t0, "views_run": 1, "instances": num,
             "solver_s_per_instance": hs["seconds_per_instance"],
             "time_limit_s": hindsight_time, "cached": bool(hs.get("cached", False)),
             "workers": settings.hindsight_workers,
             "invalid_actions": int(np.sum(hs["invalid"])), "late": int(np.sum(hs["late"])),
             "infeasible_plans": int(np.sum(~np.asarray(hs["feasible"])))}
        )  # fmt: skip
    rolling, rolling_views = None, []
    if settings.rolling_time is not None:
        from jaxvrp.eval.rolling import RollingHorizonPolicy

        full = dataclasses.replace(config, max_k1=None, max_k2=None)
        rolling = RollingHorizonPolicy(  # the episode's own view: at (M-1, N) the full one
            full, view="po", time_limit=settings.rolling_time,
            max_iterations=settings.rolling_iterations, workers=settings.hindsight_workers,
        )  # fmt: skip
        n, m = (config.num_customers, config.num_vehicles) if set_sizes is None else set_sizes
        rolling_views = [View("full", m - 1, n)]
        rolling_views += [View("k2", m - 1, k) for k in sorted(set(settings.rolling_k2)) if k < n]
    result = sweep_instances(
        set_name, config, instances, loaded, ref, views=views, samples=settings.samples,
        baselines=settings.baselines, hindsight=hs, seed=settings.seed,
        progress=settings.progress, num_devices=settings.num_devices, rolling=rolling,
        rolling_views=rolling_views, cache_dir=settings.hindsight_cache, set_sizes=set_sizes,
    )  # fmt: skip
    return SweepResult(result.rows, result.rewards, timings + result.timings)


def _merge(results: list[SweepResult]) -> SweepResult:
    out = SweepResult([], {}, [])
    for r in results:
        out.rows += r.rows
        out.rewards.update(r.rewards)
        out.timings += r.timings
    add_ratios(out.rows)
    return out


def k_sweep(
    runs: Sequence[str],
    *,
    sizes: Sequence[int] = (50, 100),
    num_instances: int = 1000,
    seed: int = 12345,
    k2_values: dict[int, Sequence[int]] | None = None,
    expert: str | None = None,
    samples: int = 1,
    baselines: bool = True,
    hindsight_time: float | dict[int, float] | None = None,
    hindsight_workers: int = 1,
    hindsight_cache: str | os.PathLike | None = None,
    env_config: EnvConfig | None = None,
    labels: Sequence[str] | None = None,
    progress: bool = True,
    num_devices: int = 1,
    vehicles: dict[int, int] | None = None,
    views: Sequence[tuple[int, int]] | None = None,
    **rolling,
) -> SweepResult:
    """The full protocol of SPEC section 6 for trained `runs` (directories or shipped
    names): for each problem size N in `sizes`, `num_instances` instances of the
    generator (the first run's training distribution, or `env_config`'s, with N
    customers) drawn from `seed`, every view of `k_grid` (`k2_values[N]` if given), the
    FO `expert` (default: `default_expert` of the first run; it must be a stage-1 run),
    the heuristics, and with `hindsight_time` the PyVRP reference (seconds per
    instance, or {N: seconds}), kept in (and reused from) `hindsight_cache`, a folder,
    when given. Sets are named "N=50, M=10". With `num_devices` > 1 each set's
    instances are split over that many devices (the same results, see
    `sweep_instances`). `rolling_time`, `rolling_k2`, `rolling_iterations` add the
    rolling-horizon baseline, and `buffers` (N, M) pads every set into one pair of
    buffers, so each method compiles once for all sizes (`SweepSettings`). A run trained
    on mixed sizes is swept at the fixed sizes asked for (its size ranges are not part of
    the sets). `vehicles` {N: M} sets the fleet per size (default: the base config's).
    `views` [(k1, k2), ...] replaces the grid with these views (axis "view"; k1 clipped
    to M-1 and k2 to N for each size), for large sizes where the grid's M-1 views of the
    k1 axis are too many."""
    settings = SweepSettings.create(
        runs, labels, expert, samples=samples, baselines=baselines,
        hindsight_workers=hindsight_workers, hindsight_cache=hindsight_cache, seed=seed,
        progress=progress, num_devices=num_devices, **rolling,
    )  # fmt: skip
    base = env_config if env_config is not None else read_config(run_path(runs[0])).env
    base = dataclasses.replace(base, num_customers_range=None, num_vehicles_range=None)
    results = []
    for size in sizes:
        if not (isinstance(size, int) and size >= 1):
            raise ValueError(f"sizes must be ints >= 1 (customers per instance); got {size!r}")
        fleet = base.num_vehicles if vehicles is None else vehicles.get(size, base.num_vehicles)
        cfg = dataclasses.replace(
            base, num_customers=size, num_vehicles=fleet, max_k1=None, max_k2=None
        )
        ks = None if k2_values is None else k2_values.get(size)
        if ks is not None and not ks:
            raise ValueError(f"no k2 value of the grid is within 1..{size} (N = {size})")
        if views is None:
            grid = k_grid(cfg, ks)
        else:
            grid = chosen_views(views, fleet, size)
        limit = hindsight_time.get(size) if isinstance(hindsight_time, dict) else hindsight_time
        results.append(
            sweep_set(settings, f"N={size}, M={cfg.num_vehicles}", cfg,
                      fixed_instances(cfg, num_instances, seed), grid, limit)
        )  # fmt: skip
    return _merge(results)


def file_sweep(
    runs: Sequence[str],
    paths: Sequence[str | os.PathLike],
    num_vehicles: int,
    *,
    speed_std: float = 0.0,
    seed: int = 12345,
    k2_values: Sequence[int] | None = None,
    expert: str | None = None,
    samples: int = 1,
    baselines: bool = True,
    hindsight_time: float | None = None,
    hindsight_workers: int = 1,
    hindsight_cache: str | os.PathLike | None = None,
    labels: Sequence[str] | None = None,
    progress: bool = True,
    num_devices: int = 1,
    views: Sequence[tuple[int, int]] | None = None,
    **rolling,
) -> SweepResult:
    """The sweep on instance files (`jaxvrp.read_instance`: Solomon or VRPLIB), one set
    per file named by its stem, each a single instance with `num_vehicles` vehicles
    (speeds drawn from `seed` when `speed_std` > 0); `k2_values` above a file's N are
    left out for it; `views` replaces the grid (clipped per file, as in `k_sweep`).
    Otherwise as `k_sweep`."""
    from jaxvrp.env.instance_files import read_instance

    settings = SweepSettings.create(
        runs, labels, expert, samples=samples, baselines=baselines,
        hindsight_workers=hindsight_workers, hindsight_cache=hindsight_cache, seed=seed,
        progress=progress, num_devices=num_devices, **rolling,
    )  # fmt: skip
    names = [Path(p).stem for p in paths]
    if len(set(names)) != len(names):
        raise ValueError(
            f"files must have distinct names (their sets are named by them); got {names}"
        )
    results = []
    for path, name in zip(paths, names, strict=True):
        cfg, instance = read_instance(path, num_vehicles, speed_std, jax.random.key(seed))
        n = cfg.num_customers
        ks = None if k2_values is None else [k for k in k2_values if k <= n]
        if ks is not None and not ks:
            raise ValueError(f"{path}: no k2 value of the grid is within 1..{n} (N = {n})")
        instances = jax.tree.map(lambda x: x[None], instance)
        if views is None:
            grid = k_grid(cfg, ks)
        else:
            grid = chosen_views(views, num_vehicles, n)
        results.append(sweep_set(settings, name, cfg, instances, grid, hindsight_time))
    return _merge(results)
