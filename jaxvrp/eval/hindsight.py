"""The perfect-information (hindsight) reference: each instance, with its realised travel
speeds and reveal times known in advance, solved as a prize-collecting VRP with hard
time windows by PyVRP (the optional extra `jaxvrp[hindsight]`), and its routes replayed
through the environment, so that the environment itself scores them.

This is the information relaxation of the paper's Theorem 2 made concrete: no policy
that learns the speeds only by travelling can beat the true hindsight optimum. PyVRP is a
heuristic solver stopped after a time limit, so its value is a *reference* (a feasible
hindsight plan, usually near the optimum), not a proven upper bound.

The model, per instance (all of PyVRP's data are integers: times in 1/100 minute):
- one depot, N optional clients; a client's prize is `price + penalty` (visiting it on
  time instead of leaving it to expire gains both), scaled by 10^6 so that one more
  client always outweighs the distance term, which only breaks ties;
- one vehicle type and one routing profile per vehicle m: the travel time from node i to
  customer n is dist(i, n) / speed[m, n], rounded up; returns to the depot cost nothing
  (vehicles need not return);
- windows [ready, due] on the start of service (earliest rounded up, latest down),
  service times rounded up, reveal times as release times (rounded up).
Rounding only ever makes the plan later than the environment's clock, and waiting is
free, so a replayed route keeps every window it keeps in PyVRP.

The replay (`RoutePolicy`) sends each vehicle, whenever it acts, to the next customer of
its route; a vehicle at the depot waits there while a customer of its remaining route is
still hidden (PyVRP's release times make a route start after all its reveals); a vehicle
whose route is done goes back to the depot and finishes; a route customer that is
no longer pending (impossible on a feasible plan) is skipped for the next one.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import importlib.metadata
import math
import multiprocessing
import os
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.constants import HIDDEN, PENDING, SERVED
from jaxvrp.env.dynamics import VRPTW
from jaxvrp.env.types import Instance
from jaxvrp.eval.evaluator import make_evaluator

SCALE = 100  # PyVRP time units per minute
PRIZE_SCALE = 10**6


def _pyvrp():
    try:
        import pyvrp
        import pyvrp.stop
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "the hindsight reference needs PyVRP: pip install 'jaxvrp[hindsight]' "
            "(or pip install pyvrp)"
        ) from e
    return pyvrp


def solve_routes(
    instance: dict[str, np.ndarray], config: EnvConfig, time_limit: float, seed: int = 0
) -> tuple[list[list[int]], bool]:
    """PyVRP's routes for ONE instance (NumPy arrays of the `Instance` fields): for each
    vehicle m the customer nodes (1..N) it visits, in order; and whether PyVRP's best
    solution is feasible (no time warp; an infeasible one is still replayed, and its
    late visits then show in the environment's score)."""
    pyvrp = _pyvrp()
    # A padded instance (jaxvrp.env.padding) is solved on its own customers and vehicles.
    n, m_count = config.num_customers, config.num_vehicles
    own_n, own_m = instance.get("num_customers"), instance.get("num_vehicles")
    m_buf = m_count
    n = n if own_n is None else int(own_n)
    m_count = m_count if own_m is None else int(own_m)
    instance = {k: v for k, v in instance.items() if k not in ("num_customers", "num_vehicles")}
    instance["customer_xy"] = instance["customer_xy"][:n]
    instance["speed"] = instance["speed"][:m_count, : n + 1]
    for name in ("ready", "due", "service", "reveal"):
        instance[name] = instance[name][:n]
    xy = np.concatenate([instance["depot_xy"][None], instance["customer_xy"]], 0).astype(float)
    dist = np.sqrt(((xy[:, None, :] - xy[None, :, :]) ** 2).sum(-1))  # [N+1, N+1]
    speed = np.asarray(instance["speed"], float)  # [M, N+1]
    # The problem as matrices (one routing profile per vehicle): the same data PyVRP's
    # modelling interface builds edge by edge, without M N^2 Python calls.
    locations = [pyvrp.Location(x=float(x), y=float(y)) for x, y in xy]
    prize = round((config.price + config.penalty) * PRIZE_SCALE)
    clients = [
        pyvrp.Client(
            location=j + 1,
            service_duration=math.ceil(float(instance["service"][j]) * SCALE),
            tw_early=math.ceil(float(instance["ready"][j]) * SCALE),
            tw_late=math.floor(float(instance["due"][j]) * SCALE),
            release_time=math.ceil(float(instance["reveal"][j]) * SCALE),
            prize=prize,
            required=False,
        )
        for j in range(n)
    ]
    vehicle_types = [
        pyvrp.VehicleType(num_available=1, profile=v, unit_distance_cost=1) for v in range(m_count)
    ]
    distance = np.ceil(dist * SCALE).astype(np.int64)
    distance[:, 0] = 0  # returns to the depot are free
    durations = []
    for vehicle in range(m_count):
        travel = np.ceil(dist * SCALE / speed[vehicle][None, :]).astype(np.int64)
        travel[:, 0] = 0
        durations.append(travel)
    data = pyvrp.ProblemData(
        locations, clients, [pyvrp.Depot(location=0)], vehicle_types,
        [distance] * m_count, durations,
    )  # fmt: skip
    result = pyvrp.solve(
        data, pyvrp.stop.MaxRuntime(time_limit), seed=seed, collect_stats=False, display=False
    )
    routes: list[list[int]] = [[] for _ in range(m_buf)]
    for route in result.best.routes():
        routes[route.vehicle_type()] = [int(a.idx) + 1 for a in route.schedule() if a.is_client()]
    return routes, bool(result.best.is_feasible())


def routes_array(routes: list[list[int]], num_customers: int) -> np.ndarray:
    """[M, N+1] int32: each vehicle's route padded with 0 (at least one 0 at the end)."""
    out = np.zeros((len(routes), num_customers + 1), np.int32)
    for m, route in enumerate(routes):
        out[m, : len(route)] = route
    return out


@dataclasses.dataclass(frozen=True)
class RoutePolicy:
    """A rollout policy that follows fixed `routes` [B, M, N+1] (one plan per episode of
    the batch). Carry: (an episode's routes [M, N+1], the position of each vehicle in
    its route [M]), from `init_carry(states)`. Reads the full state (the plan is made in
    hindsight)."""

    routes: jax.Array  # [B, M, N+1] int32, each route padded with 0

    def init_carry(self, states):
        del states
        return self.routes, jnp.zeros(self.routes.shape[:2], jnp.int32)

    def __call__(self, key, state, timestep, carry):
        del key, timestep
        routes, position = carry
        v = state.vehicle
        route = routes[v]  # [N+1], padded with 0 (its last entry is always 0)
        status = jnp.concatenate([jnp.full((1,), SERVED, jnp.int32), state.status])  # node order
        # A route customer that is no longer pending or hidden (it cannot happen on a
        # feasible plan) is skipped: the vehicle takes the next one in the same decision.
        ahead = (jnp.arange(route.shape[0]) >= position[v]) & (route > 0)
        alive = ahead & ((status[route] == PENDING) | (status[route] == HIDDEN))
        pos = jnp.where(jnp.any(alive), jnp.argmax(alive), route.shape[0] - 1)
        nxt = route[pos]
        at_depot = state.vehicle_node[v] == 0
        wait = at_depot & jnp.any(alive & (status[route] == HIDDEN))
        go = (nxt > 0) & (status[nxt] == PENDING) & ~wait
        node = jnp.where(go, nxt, 0)
        position = position.at[v].set(jnp.where(go, pos + 1, pos).astype(jnp.int32))
        return node, {}, (routes, position)


def replay(config: EnvConfig, instances: Instance, routes: np.ndarray) -> dict[str, np.ndarray]:
    """Scores routes [I, M, N+1] on `instances` [I] in the environment (full view):
    per-instance reward, served, late, expired, and invalid (actions outside the mask,
    0 on a valid plan)."""
    env = VRPTW(dataclasses.replace(config, max_k1=None, max_k2=None))
    num = int(instances.ready.shape[0])
    k1 = jnp.full((num,), config.num_vehicles - 1, jnp.int32)
    k2 = jnp.full((num,), config.num_customers, jnp.int32)
    run = jax.jit(make_evaluator(env, RoutePolicy))
    out = run(jnp.asarray(routes, jnp.int32), jax.random.key(0), instances, k1, k2)
    return {
        name: np.asarray(out[name]) for name in ("reward", "served", "late", "expired", "invalid")
    }


def _solve_one(args):
    instance, config, time_limit, seed = args
    t0 = time.perf_counter()
    routes, feasible = solve_routes(instance, config, time_limit, seed)
    return routes_array(routes, config.num_customers), time.perf_counter() - t0, feasible


def hindsight_reference(
    config: EnvConfig,
    instances: Instance,
    time_limit: float = 1.0,
    *,
    workers: int = 1,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, Any]:
    """The hindsight reference of every instance [I]: PyVRP with `time_limit` seconds
    per instance (in `workers` processes), replayed in the environment. Returns the
    replay's per-instance arrays (reward, served, late, expired, invalid), the routes
    [I, M, N+1], `feasible` [I] (PyVRP's own verdict on its best solution) and
    `seconds_per_instance` (the solver's wall time, mean)."""
    if not (time_limit > 0):
        raise ValueError(f"time_limit must be > 0 seconds; got {time_limit!r}")
    if not (isinstance(workers, int) and workers >= 1):
        raise ValueError(f"workers must be an int >= 1; got {workers!r}")
    _pyvrp()
    arrays = jax.tree.map(np.asarray, instances)
    num = arrays.ready.shape[0]
    jobs = [
        (
            {
                f.name: getattr(arrays, f.name)[i]
                for f in dataclasses.fields(Instance)
                if getattr(arrays, f.name) is not None
            },
            config,
            time_limit,
            seed,
        )
        for i in range(num)
    ]
    bar = tqdm(total=num, desc="hindsight (PyVRP)", unit="inst", disable=not progress)
    if workers == 1:
        results = []
        for job in jobs:
            results.append(_solve_one(job))
            bar.update(1)
    else:
        spawn = multiprocessing.get_context("spawn")  # JAX threads do not survive fork
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=spawn) as pool:
            results = []
            for r in pool.map(_solve_one, jobs, chunksize=4):
                results.append(r)
                bar.update(1)
    bar.close()
    routes = np.stack([r[0] for r in results])
    out = replay(config, instances, routes)
    out["routes"] = routes
    out["feasible"] = np.array([r[2] for r in results])
    out["seconds_per_instance"] = float(np.mean([r[1] for r in results]))
    return out


def cached_hindsight_reference(
    path: str | os.PathLike | None,
    config: EnvConfig,
    instances: Instance,
    time_limit: float,
    **kwargs,
) -> dict[str, Any]:
    """`hindsight_reference`, its plans kept in `path` (.npz, written atomically) and
    reused when present and made for the same instances (a fingerprint of their arrays),
    config, time limit, solver seed and PyVRP version, so that a rerun or a crash after
    the solve loses nothing. Reused plans are replayed again (cheap), so the scores are
    always the current environment's. `path` None: no cache. Loading unpickles nothing
    (`allow_pickle=False`)."""
    if path is None:
        return hindsight_reference(config, instances, time_limit, **kwargs)
    path = Path(path)
    key = _cache_key(instances, config, time_limit, kwargs.get("seed", 0))
    if path.exists():
        with np.load(path, allow_pickle=False) as data:
            if "key" in data and str(data["key"]) == key:
                out = replay(config, instances, data["routes"])
                out["routes"] = data["routes"]
                out["feasible"] = data["feasible"]
                out["seconds_per_instance"] = float(data["seconds_per_instance"])
                out["cached"] = True
                return out
    out = hindsight_reference(config, instances, time_limit, **kwargs)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(
        tmp,
        key=np.asarray(key),
        routes=out["routes"],
        feasible=out["feasible"],
        seconds_per_instance=np.asarray(out["seconds_per_instance"]),
    )
    os.replace(tmp, path)
    return out


def _cache_key(instances: Instance, config: EnvConfig, time_limit: float, seed: int) -> str:
    settings = {
        "config": dataclasses.asdict(config),
        "time_limit": time_limit,
        "seed": seed,
        "scale": SCALE,
        "prize_scale": PRIZE_SCALE,
    }
    return fingerprint(instances, settings)


def fingerprint(instances: Instance, settings: dict[str, Any]) -> str:
    """A hex digest of the instances' arrays, `settings` (JSON-able) and PyVRP's
    version: the key of a cached solve."""
    import json

    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(instances):
        digest.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    settings = {**settings, "pyvrp": importlib.metadata.version("pyvrp")}
    digest.update(json.dumps(settings, sort_keys=True, default=str).encode())
    return digest.hexdigest()
