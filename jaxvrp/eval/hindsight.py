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
  customer n is dist(i, n) / speed[m, n], rounded up; the last return to the depot costs
  nothing (vehicles need not return);
- windows [ready, due] on the start of service (earliest rounded up, latest down),
  service times rounded up, reveal times as release times (rounded up).
Rounding only ever makes the plan later than the environment's clock, and waiting is
free, so a replayed route keeps every window it keeps in PyVRP.

Static instances (`dynamic_ratio` 0): one trip a vehicle. With dynamic requests
(`dynamic_ratio` > 0) a vehicle's route is a sequence of trips from the depot (PyVRP's
reload depots; a load of one a customer under a bound of N, which never binds, lets its
search place the returns): a trip starts once all its customers are revealed (PyVRP
applies release times per trip), a return between trips takes its travel time, and a
virtual second depot at no distance from anywhere ends each route, so the last return
stays free. One trip a vehicle would hold the whole route at the depot until its last
customer is revealed (benchmarks/RESULTS.md, "Dynamic requests", measures the
difference). The environment allows more than either model: a vehicle already out may
take a customer revealed since it left, so on dynamic instances the plan is a feasible
clairvoyant plan of a restricted kind, and needs a longer time limit than a static one
to stand above the policies
(benchmarks/dynamic.py gives it 4 s at N = 50, 8 s at N = 100).

The replay (`RoutePolicy`) sends each vehicle, whenever it acts, to the next customer of
its route; at a 0 between trips it goes back to the depot; at the depot it waits while a
customer of its current trip is still hidden (the release times); a vehicle whose route
is done goes back to the depot and finishes; a route customer that is no longer pending
(impossible on a feasible plan) is skipped for the next one.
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
    instance: dict[str, np.ndarray],
    config: EnvConfig,
    time_limit: float,
    seed: int = 0,
    trip_size: int | None = None,
) -> tuple[list[list[int]], bool]:
    """PyVRP's routes for ONE instance (NumPy arrays of the `Instance` fields): for each
    vehicle m the customer nodes (1..N) it visits, in order, a 0 between two trips (a
    return to the depot); and whether PyVRP's best solution is feasible (no time warp;
    an infeasible one is still replayed, and its late visits then show in the
    environment's score).

    `trip_size` None: one trip a vehicle (returns to the depot are free). An int: trips
    of at most `trip_size` customers, each starting at the depot once its customers are
    revealed (PyVRP's release times hold per trip), returns between trips at their
    travel time and the last one free (a second, virtual depot at no distance from
    anywhere ends every route)."""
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
    trips = trip_size is not None
    if trips:  # node order: depot, end depot, customers
        order = np.concatenate([[0, 0], np.arange(1, n + 1)])
        xy, dist, speed = xy[order], dist[np.ix_(order, order)], speed[:, order]
    first = 2 if trips else 1  # the location of customer 1
    # The problem as matrices (one routing profile per vehicle): the same data PyVRP's
    # modelling interface builds edge by edge, without M N^2 Python calls.
    locations = [pyvrp.Location(x=float(x), y=float(y)) for x, y in xy]
    prize = round((config.price + config.penalty) * PRIZE_SCALE)
    clients = [
        pyvrp.Client(
            location=j + first,
            delivery=[1] if trips else [],
            service_duration=math.ceil(float(instance["service"][j]) * SCALE),
            tw_early=math.ceil(float(instance["ready"][j]) * SCALE),
            tw_late=math.floor(float(instance["due"][j]) * SCALE),
            release_time=math.ceil(float(instance["reveal"][j]) * SCALE),
            prize=prize,
            required=False,
        )
        for j in range(n)
    ]
    depots, trip = [pyvrp.Depot(location=0)], {}
    if trips:
        depots.append(pyvrp.Depot(location=1))
        trip = {"capacity": [trip_size], "start_depot": 0, "end_depot": 1, "reload_depots": [0]}
    vehicle_types = [
        pyvrp.VehicleType(num_available=1, profile=v, unit_distance_cost=1, **trip)
        for v in range(m_count)
    ]
    end = 1 if trips else 0  # the depot that ends a route: reached at no cost
    distance = np.ceil(dist * SCALE).astype(np.int64)
    distance[:, end] = 0
    durations = []
    for vehicle in range(m_count):
        travel = np.ceil(dist * SCALE / speed[vehicle][None, :]).astype(np.int64)
        travel[:, end] = 0
        durations.append(travel)
    data = pyvrp.ProblemData(
        locations, clients, depots, vehicle_types, [distance] * m_count, durations
    )
    result = pyvrp.solve(
        data, pyvrp.stop.MaxRuntime(time_limit), seed=seed, collect_stats=False, display=False
    )
    routes: list[list[int]] = [[] for _ in range(m_buf)]
    for route in result.best.routes():
        nodes, trip = [], 0
        for a in route.schedule():
            if a.is_client():
                if a.trip != trip and nodes:
                    nodes.append(0)
                trip = a.trip
                nodes.append(int(a.idx) + 1)  # a client activity: its client index
        routes[route.vehicle_type()] = nodes
    return routes, bool(result.best.is_feasible())


def routes_array(routes: list[list[int]], num_customers: int, trips: bool = False) -> np.ndarray:
    """[M, N+1] int32 (`trips`: [M, 2N], room for a 0 between any two customers): each
    vehicle's route padded with 0 (at least one 0 at the end)."""
    width = 2 * num_customers if trips else num_customers + 1
    out = np.zeros((len(routes), width), np.int32)
    for m, route in enumerate(routes):
        out[m, : len(route)] = route
    return out


@dataclasses.dataclass(frozen=True)
class RoutePolicy:
    """A rollout policy that follows fixed `routes` [B, M, L] (one plan per episode of
    the batch; a route: customer nodes in order, a 0 between two trips, 0s after its
    end). Carry: (an episode's routes [M, L], the position of each vehicle in its route
    [M]), from `init_carry(states)`. Reads the full state (the plan is made in
    hindsight).

    When vehicle v acts, it takes the first entry of its route from its position on
    that is a customer still PENDING or HIDDEN (others, impossible on a feasible plan,
    are skipped), or, away from the depot, a 0 before such a customer (it goes back to
    the depot). At the depot it waits (action 0) while a customer of its current trip
    (up to the next 0) is still hidden; away from it, a hidden next customer sends it
    back to the depot. A vehicle whose route is done goes back to the depot and
    finishes."""

    routes: jax.Array  # [B, M, L] int32

    def init_carry(self, states):
        del states
        return self.routes, jnp.zeros(self.routes.shape[:2], jnp.int32)

    def __call__(self, key, state, timestep, carry):
        del key, timestep
        routes, position = carry
        v = state.vehicle
        route = routes[v]  # [L]
        length = route.shape[0]
        status = jnp.concatenate([jnp.full((1,), SERVED, jnp.int32), state.status])  # node order
        at_depot = state.vehicle_node[v] == 0
        index = jnp.arange(length)
        ahead = index >= position[v]
        live = (route > 0) & ((status[route] == PENDING) | (status[route] == HIDDEN))
        live_after = jnp.cumsum(live[::-1])[::-1] - live > 0  # a live customer after i
        marker = (route == 0) & live_after & ~at_depot  # a return between trips
        act = ahead & (live | marker)
        pos = jnp.where(jnp.any(act), jnp.argmax(act), length - 1)
        nxt = route[pos]
        # The trip of `pos`: its entries up to the next 0.
        trip = (index >= pos) & (jnp.cumsum(route == 0) == jnp.cumsum(route == 0)[pos])
        wait = at_depot & jnp.any(trip & live & (status[route] == HIDDEN))
        go = (nxt > 0) & (status[nxt] == PENDING) & ~wait
        node = jnp.where(go, nxt, 0)
        step = go | ((nxt == 0) & jnp.any(act))  # past a customer taken or a return made
        position = position.at[v].set(jnp.where(step, pos + 1, pos).astype(jnp.int32))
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


def uses_trips(config: EnvConfig) -> bool:
    """Whether the hindsight plans of `config`'s instances are made of trips: where
    requests are revealed during the day (`dynamic_ratio` > 0)."""
    return config.dynamic_ratio > 0


def _solve_one(args):
    instance, config, time_limit, seed = args
    t0 = time.perf_counter()
    trips = uses_trips(config)
    # Any bound at or above N lets PyVRP's search place returns between trips; none binds.
    routes, feasible = solve_routes(
        instance, config, time_limit, seed, trip_size=config.num_customers if trips else None
    )
    out = routes_array(routes, config.num_customers, trips)
    return out, time.perf_counter() - t0, feasible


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
    if uses_trips(config):  # plans of one trip a vehicle, made before, are not reused
        settings["plan"] = "trips"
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
