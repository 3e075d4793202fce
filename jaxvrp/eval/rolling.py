"""The online operations-research baseline: rolling-horizon re-optimisation with PyVRP.

At every decision the acting vehicle re-plans what it knows: the pending customers and
the vehicles of its observation (the FO view: every pending customer and every vehicle;
a PO view: its k2 nearest pending customers and k1 nearest vehicles), as a
prize-collecting VRP with hard time windows at the mean speed V, every vehicle starting
from its current node at its availability time. The acting vehicle then takes the first
stop of its own route, or the depot when its route is empty (at the depot: wait for the
next reveal, or finish). Nothing else is kept between decisions: each re-plan starts
afresh.

The model of one re-plan (PyVRP's data are integers: times in 1/100 minute, relative to
now):

- locations: the depot, each planned vehicle's current position, each known customer;
- one vehicle type per vehicle, starting at its own position no earlier than its
  availability time and ending at the depot, where returns cost nothing (the episode
  scores customers only; a vehicle need not come back);
- one optional client per customer, windows [ready, due] on the start of service
  (rounded inwards; a window narrower than the rounding becomes its start), service
  times rounded up, travel times dist / V rounded up;
- the objective, lexicographic through its scales: the most customers (a prize of
  (price + penalty) x 10^6 each), then the fewest vehicles other than the acting one (a
  fixed cost of 4 x 10^5 each), then distance (in 1/100 km, below either).
The middle term makes the vehicle that must decide now take the work among equally good
plans. Without it a vehicle at the depot whose plan gave its customers to others chose
the depot, which ends its day for good when no request is hidden (the environment has no
"wait a while" action); in a PO view, where the other vehicles see other customers and
do not follow this vehicle's plan, that retired whole fleets (16 generated instances at
N = 100, M = 10, 0.02 s per re-plan, k2 = 20: 2.8 without the term, 77.1 with it; the
full view: 87.6 and 89.1).
Travel is planned at the fleet's mean speed V (a heterogeneous fleet's `speed_factors`
are not used; every fleet of the study is homogeneous): the realised speeds, which only
the hindsight reference knows, make some planned visits late.

How it is driven: the policy is a `jaxvrp.env.rollout` policy like any other. It reads
only the observation it is given (so the PO variant cannot see past the vehicle's view)
and hands it to the host through `jax.pure_callback`; under the rollout's `vmap` the
callback receives the whole batch at each decision and solves the live episodes' problems
in a pool of worker processes. Each re-plan stops after `time_limit` seconds (or, with
`max_iterations`, after that many iterations of PyVRP's search, which makes the baseline
reproducible run to run).
"""

from __future__ import annotations

import atexit
import concurrent.futures
import dataclasses
import math
import multiprocessing
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.dynamics import VRPTW
from jaxvrp.env.heuristics import slot_to_node
from jaxvrp.env.types import Observation, State, TimeStep

SCALE = 100  # PyVRP time units per minute (as the hindsight reference)
# Objective, in this order: customers served (a prize each), then the fewest other
# vehicles used (a fixed cost for each, none for the acting one), then distance. A plan's
# distance stays below 4 x 10^5 (4,000 km in 1/100 km), and a prize outweighs the fixed
# cost. (Larger scales pushed PyVRP's penalties for infeasibility to their bound.)
PRIZE_SCALE = 10**6
OTHER_VEHICLE_COST = 4 * 10**5
VIEWS = ("fo", "po")

# Per-process counters of the re-plans (read by `replan_stats`).
_STATS = {"replans": 0, "seconds": 0.0}


def _pyvrp():
    try:
        import pyvrp
        import pyvrp.stop
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "the rolling-horizon baseline needs PyVRP: pip install 'jaxvrp[hindsight]' "
            "(or pip install pyvrp)"
        ) from e
    return pyvrp


@dataclasses.dataclass(frozen=True)
class Replan:
    """What one re-plan needs from ONE observation (NumPy arrays) and the static settings."""

    self_features: np.ndarray  # [3]: x, y, t of the acting vehicle
    depot_features: np.ndarray  # [3]: dx, dy, dist of the depot
    customer_features: np.ndarray  # [K2, 8]
    customer_mask: np.ndarray  # [K2] bool
    vehicle_features: np.ndarray  # [K1, 5]
    vehicle_mask: np.ndarray  # [K1] bool
    mean_speed: float
    price_plus_penalty: float
    time_limit: float
    max_iterations: int | None
    seed: int


def first_stop(replan: Replan) -> int:
    """The action slot (0 = depot, i = customer slot i-1) of the acting vehicle's first
    stop in a fresh plan of everything `replan` holds."""
    pyvrp = _pyvrp()
    slots = np.flatnonzero(replan.customer_mask)
    if slots.size == 0:
        return 0
    x, y = float(replan.self_features[0]), float(replan.self_features[1])
    cust = replan.customer_features[slots]  # [C, 8]: dx, dy, dist, ready-t, due-t, ...
    vf = replan.vehicle_features
    others = np.flatnonzero(replan.vehicle_mask & (vf[:, 4] < 0.5))  # observed, not done
    # Locations: the depot, the vehicles (the acting one first), the customers.
    depot = np.array([x, y]) + replan.depot_features[:2]
    vehicles = np.concatenate([np.array([[x, y]]), np.array([x, y]) + vf[others, :2]])
    avail = np.concatenate([[0.0], np.maximum(vf[others, 3], 0.0)])
    xy = np.concatenate([depot[None], vehicles, np.array([x, y]) + cust[:, :2]])
    num_v = vehicles.shape[0]
    dist = np.sqrt(((xy[:, None, :] - xy[None, :, :]) ** 2).sum(-1))
    travel = np.ceil(dist * SCALE / replan.mean_speed).astype(np.int64)
    travel[:, 0] = 0  # returns to the depot are free
    locations = [pyvrp.Location(x=float(a), y=float(b)) for a, b in xy]
    depots = [pyvrp.Depot(location=i) for i in range(1 + num_v)]
    prize = round(replan.price_plus_penalty * PRIZE_SCALE)
    early = [math.ceil(max(float(cust[c, 3]), 0.0) * SCALE) for c in range(slots.size)]
    late = [max(math.floor(float(cust[c, 4]) * SCALE), 0) for c in range(slots.size)]
    clients = [
        pyvrp.Client(
            location=1 + num_v + c,
            service_duration=math.ceil(float(cust[c, 5]) * SCALE),
            tw_early=early[c],
            tw_late=max(late[c], early[c]),  # a window narrower than the rounding: its start
            prize=prize,
            required=False,
        )
        for c in range(slots.size)
    ]

    def plan(prefer_acting: bool = True) -> int:
        vehicle_types = [
            pyvrp.VehicleType(
                num_available=1,
                start_depot=1 + i,
                end_depot=0,
                fixed_cost=OTHER_VEHICLE_COST if prefer_acting and i > 0 else 0,
                tw_early=math.ceil(float(avail[i]) * SCALE),
                unit_distance_cost=1,
            )
            for i in range(num_v)
        ]
        data = pyvrp.ProblemData(locations, clients, depots, vehicle_types, [travel], [travel])
        stop = pyvrp.stop.MaxRuntime(replan.time_limit)
        if replan.max_iterations is not None:
            stop = pyvrp.stop.MultipleCriteria(
                [pyvrp.stop.MaxIterations(replan.max_iterations), stop]
            )
        t0 = time.perf_counter()
        result = pyvrp.solve(data, stop, seed=replan.seed, collect_stats=False, display=False)
        _STATS["replans"] += 1
        _STATS["seconds"] += time.perf_counter() - t0
        for route in result.best.routes():
            if route.vehicle_type() == 0:  # the acting vehicle
                for activity in route.schedule():
                    if activity.is_client():
                        return int(slots[activity.idx]) + 1
        return 0

    return plan()


def _first_stops(replans: list[Replan]) -> tuple[list[int], int, float]:
    """`first_stop` of several problems in one worker, with the worker's solve time."""
    start = dict(_STATS)
    out = [first_stop(r) for r in replans]
    return out, _STATS["replans"] - start["replans"], _STATS["seconds"] - start["seconds"]


_POOLS: dict[int, concurrent.futures.ProcessPoolExecutor] = {}


def _pool(workers: int) -> concurrent.futures.ProcessPoolExecutor:
    if workers not in _POOLS:
        spawn = multiprocessing.get_context("spawn")  # JAX threads do not survive fork
        _POOLS[workers] = concurrent.futures.ProcessPoolExecutor(workers, mp_context=spawn)
    return _POOLS[workers]


@atexit.register
def _close_pools() -> None:
    for pool in _POOLS.values():
        pool.shutdown(wait=False, cancel_futures=True)
    _POOLS.clear()


def replan_stats() -> dict[str, float]:
    """Re-plans solved so far in this process (its workers included) and their mean
    solve time in seconds."""
    n = _STATS["replans"]
    return {"replans": n, "seconds_per_replan": _STATS["seconds"] / n if n else 0.0}


def reset_replan_stats() -> None:
    _STATS["replans"], _STATS["seconds"] = 0, 0.0


@dataclasses.dataclass(frozen=True)
class RollingHorizonPolicy:
    """The rolling-horizon baseline as a rollout policy (module docstring).

    `view="fo"` re-plans on `env.observe_full(state)`, `view="po"` on the acting
    vehicle's own observation (`timestep.observation`, with the episode's k). Each
    re-plan stops after `time_limit` seconds (and after `max_iterations` of PyVRP's
    search when given); `workers` processes solve a batch's problems side by side.
    Deterministic up to the time limit (`seed` is PyVRP's). No carry.
    """

    config: EnvConfig
    view: str = "fo"
    time_limit: float = 0.02
    max_iterations: int | None = None
    workers: int = 1
    seed: int = 0

    def __post_init__(self):
        if self.view not in VIEWS:
            raise ValueError(f"RollingHorizonPolicy.view must be one of {VIEWS}; got {self.view!r}")
        if not (isinstance(self.time_limit, (int, float)) and self.time_limit > 0):
            raise ValueError(
                f"RollingHorizonPolicy.time_limit must be > 0 seconds; got {self.time_limit!r}"
            )
        it = self.max_iterations
        if it is not None and not (isinstance(it, int) and it >= 1):
            raise ValueError(
                f"RollingHorizonPolicy.max_iterations must be None or >= 1; got {it!r}"
            )
        if not (isinstance(self.workers, int) and self.workers >= 1):
            raise ValueError(
                f"RollingHorizonPolicy.workers must be an int >= 1; got {self.workers!r}"
            )

    def observation(self, state: State, timestep: TimeStep) -> Observation:
        if self.view == "po":
            return timestep.observation
        return VRPTW(self.config).observe_full(state)

    def __call__(self, key: jax.Array, state: State, timestep: TimeStep, carry: Any = None):
        del key
        obs = self.observation(state, timestep)
        args = (
            obs.self_features,
            obs.depot_features,
            obs.customer_features,
            obs.customer_mask,
            obs.vehicle_features,
            obs.vehicle_mask,
            ~state.done,
        )
        slot = jax.pure_callback(
            self._plan, jax.ShapeDtypeStruct((), jnp.int32), *args, vmap_method="expand_dims"
        )
        return slot_to_node(obs, slot), {}, carry

    def _plan(self, self_f, depot_f, cust_f, cust_m, veh_f, veh_m, live) -> np.ndarray:
        """Host side: the first stop of every live problem of the batch (a leading batch
        axis under `vmap`, none for a lone call)."""
        single = np.ndim(self_f) == 1
        arrays = [np.asarray(a) for a in (self_f, depot_f, cust_f, cust_m, veh_f, veh_m, live)]
        if single:
            arrays = [a[None] for a in arrays]
        batch = arrays[0].shape[0]
        arrays = [np.broadcast_to(a, (batch, *a.shape[1:])) for a in arrays]
        cfg = self.config
        problems = [
            Replan(
                *(a[b] for a in arrays[:6]),
                mean_speed=cfg.mean_speed,
                price_plus_penalty=cfg.price + cfg.penalty,
                time_limit=float(self.time_limit),
                max_iterations=self.max_iterations,
                seed=self.seed,
            )
            for b in range(batch)
            if arrays[6][b]
        ]
        stops = self._solve(problems)
        out = np.zeros((batch,), np.int32)
        out[np.flatnonzero(arrays[6])] = stops
        return out[0] if single else out

    def _solve(self, problems: list[Replan]) -> list[int]:
        if self.workers == 1 or len(problems) <= 1:
            return [first_stop(p) for p in problems]
        parts = np.array_split(np.arange(len(problems)), self.workers)
        chunks = [[problems[i] for i in part] for part in parts if part.size]
        stops: list[int] = []
        for out, replans, seconds in _pool(self.workers).map(_first_stops, chunks):
            stops += out
            _STATS["replans"] += replans
            _STATS["seconds"] += seconds
        return stops
