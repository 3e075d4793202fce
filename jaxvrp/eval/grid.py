"""The k-grid of the sweep (every run at views from narrow to full) and its fixed
instance sets.

Grid (`k_grid`): k1 in 1..M-1 with k2 = N (axis "k1", the paper's Fig. 4), and k2 in a
grid up to N with k1 = M-1 (axis "k2", Fig. 5). The full view (M-1, N) is on both axes
(when the k2 grid reaches N, as the default one does): `sweep_instances` evaluates it
once per method and gives it a row on each axis, the tables list it once. The FO expert
and the hindsight reference do not depend on k and are evaluated once per problem size
(axis "full").
Every method and every view runs on the same instances (`fixed_instances`: common random
numbers, since the travel speeds and reveal times are part of an `Instance`, drawn once
from the set's seed).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import numpy as np

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.dynamics import VRPTW
from jaxvrp.env.types import Instance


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
    `default_k2_values(N)`) at k1 = M-1, so (M-1, N) is on both axes when `k2_values`
    holds N. A k2 outside 1..N raises `ValueError`."""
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


def chosen_views(views: Sequence[tuple[int, int]], m: int, n: int) -> list[View]:
    """The (k1, k2) pairs `views` as sweep views of a set of n customers and m vehicles:
    k1 clipped to m-1 and k2 to n, duplicates merged, in order."""
    picked = {(min(k1, m - 1), min(k2, n)) for k1, k2 in views}
    return [View("view", k1, k2) for k1, k2 in sorted(picked)]
