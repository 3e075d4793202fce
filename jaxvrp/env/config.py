"""Static environment settings: a frozen dataclass validated on construction."""

from __future__ import annotations

import dataclasses
import math


def _check(ok: bool, field: str, allowed: str, value: object) -> None:
    if not ok:
        raise ValueError(f"EnvConfig.{field} must be {allowed}; got {value!r}")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static settings of a PO-VRPTW environment (the paper's Tables I and II).

    Everything here fixes array shapes or instance distributions, so it is hashable
    and never traced. Invalid values raise `ValueError` naming the field and its
    allowed range.

    Attributes:
      num_customers: N, customers per instance (nodes 1..N; node 0 is the depot).
      num_vehicles: M, vehicles per instance.
      horizon: H, minutes; a vehicle whose availability time reaches H is done.
      mean_speed: V, km/min; the mean of the per-(vehicle, node) speed distribution.
      speed_std: standard deviation of the speeds, km/min (paper: 0.2).
      min_speed_ratio: speeds are clipped below at `min_speed_ratio * mean_speed`.
      speed_factors: heterogeneous fleet, one mean-speed factor f_m per vehicle
        (speed[m, n] ~ N(V f_m, speed_std^2)); `None` means all 1.
      grid_size: coordinates are integers in 0..grid_size (km).
      price: r_j, reward of a customer served on time.
      penalty: c_pen, cost of a late visit or an expired customer.
      service_range: (lo, hi) of the integer service time U(lo, hi), minutes.
      window_range: (lo, hi) of the integer window width U(lo, hi), minutes.
      p_tw_choices: the set p_TW is drawn from, once per instance.
      dynamic_ratio: probability that a customer is a dynamic request, unknown at t=0.
      max_k1: K1, static size of the vehicle-neighbour buffer (k1 <= K1 <= M-1);
        `None` means M-1.
      max_k2: K2, static size of the customer-neighbour buffer (1 <= k2 <= K2 <= N);
        `None` means N.
      num_customers_range: (lo, hi) with 1 <= lo <= hi <= N: `generate` draws each
        instance's own number of customers n ~ U(lo, hi) inside the buffers of N
        (customers n+1..N are padding, absent from the episode; `jaxvrp.env.padding`);
        `None` means n = N.
      num_vehicles_range: (lo, hi) with 1 <= lo <= hi <= M: each instance's own number
        of vehicles m ~ U(lo, hi) (vehicles m..M-1 absent); `None` means m = M.
      fleet_ratio_range: (lo, hi) with 0 < lo <= hi: each instance's fleet follows its
        own number of customers, m = round(r n) clipped to [1, M] with r drawn uniformly
        from [lo, hi] (a float), e.g. (0.05, 0.25) for M from n/20 to n/4; instead of
        `num_vehicles_range` (give one or neither); `None`: no ratio.
    """

    num_customers: int = 50
    num_vehicles: int = 10
    horizon: float = 480.0
    mean_speed: float = 1.0
    speed_std: float = 0.2
    min_speed_ratio: float = 0.1
    speed_factors: tuple[float, ...] | None = None
    grid_size: int = 100
    price: float = 1.0
    penalty: float = 1.0
    service_range: tuple[int, int] = (10, 30)
    window_range: tuple[int, int] = (30, 90)
    p_tw_choices: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0)
    dynamic_ratio: float = 0.0
    max_k1: int | None = None
    max_k2: int | None = None
    num_customers_range: tuple[int, int] | None = None
    num_vehicles_range: tuple[int, int] | None = None
    fleet_ratio_range: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        n, m = self.num_customers, self.num_vehicles
        _check(is_int(n) and n >= 1, "num_customers", "an int >= 1", n)
        _check(is_int(m) and m >= 1, "num_vehicles", "an int >= 1", m)
        for name in ("horizon", "mean_speed"):
            v = getattr(self, name)
            _check(is_finite(v) and v > 0, name, "a finite number > 0", v)
        for name in ("speed_std", "price", "penalty"):
            v = getattr(self, name)
            _check(is_finite(v) and v >= 0, name, "a finite number >= 0", v)
        r = self.min_speed_ratio
        _check(is_finite(r) and 0 < r <= 1, "min_speed_ratio", "in (0, 1]", r)
        g = self.grid_size
        _check(is_int(g) and g >= 1, "grid_size", "an int >= 1", g)
        for name in ("service_range", "window_range"):
            lo_hi = getattr(self, name)
            ok = (
                isinstance(lo_hi, tuple)
                and len(lo_hi) == 2
                and all(is_int(x) for x in lo_hi)
                and 0 <= lo_hi[0] <= lo_hi[1]
            )
            _check(ok, name, "a pair of ints (lo, hi) with 0 <= lo <= hi", lo_hi)
        p = self.p_tw_choices
        ok = isinstance(p, tuple) and len(p) >= 1 and all(is_finite(x) and 0 <= x <= 1 for x in p)
        _check(ok, "p_tw_choices", "a non-empty tuple of probabilities in [0, 1]", p)
        d = self.dynamic_ratio
        _check(is_finite(d) and 0 <= d <= 1, "dynamic_ratio", "in [0, 1]", d)
        f = self.speed_factors
        if f is not None:
            ok = isinstance(f, tuple) and len(f) == m and all(is_finite(x) and x > 0 for x in f)
            _check(ok, "speed_factors", f"None or a tuple of {m} numbers > 0", f)
        k1 = self.max_k1
        if k1 is not None:
            _check(
                is_int(k1) and 0 <= k1 <= m - 1,
                "max_k1",
                f"None or an int in [0, {m - 1}]",
                k1,
            )
        k2 = self.max_k2
        if k2 is not None:
            _check(is_int(k2) and 1 <= k2 <= n, "max_k2", f"None or an int in [1, {n}]", k2)
        for name, full, size in (
            ("num_customers_range", n, "num_customers"),
            ("num_vehicles_range", m, "num_vehicles"),
        ):
            r = getattr(self, name)
            ok = r is None or (
                isinstance(r, tuple)
                and len(r) == 2
                and all(is_int(x) for x in r)
                and 1 <= r[0] <= r[1] <= full
            )
            _check(ok, name, f"None or (lo, hi) with 1 <= lo <= hi <= {size} = {full}", r)
        r = self.fleet_ratio_range
        ok = r is None or (
            isinstance(r, tuple)
            and len(r) == 2
            and all(is_finite(x) for x in r)
            and 0 < r[0] <= r[1]
        )
        _check(ok, "fleet_ratio_range", "None or (lo, hi) with 0 < lo <= hi", r)
        if r is not None and self.num_vehicles_range is not None:
            _check(False, "fleet_ratio_range", "None when num_vehicles_range is given", r)

    @property
    def num_nodes(self) -> int:
        """N + 1: the depot (node 0) and the customers (1..N)."""
        return self.num_customers + 1

    @property
    def K1(self) -> int:  # noqa: N802 - the name the docs use
        """Static size of the vehicle-neighbour buffer."""
        return self.num_vehicles - 1 if self.max_k1 is None else self.max_k1

    @property
    def K2(self) -> int:  # noqa: N802 - the name the docs use
        """Static size of the customer-neighbour buffer."""
        return self.num_customers if self.max_k2 is None else self.max_k2

    @property
    def max_steps(self) -> int:
        """Worst-case number of decisions in an episode (the bound `rollout` runs to).

        N visits + at most N returns to the depot (each follows a visit) + per vehicle
        at most one wait at the depot per distinct positive reveal time, plus one finish.
        With `dynamic_ratio` 0 there is no positive reveal time (`init` rejects an
        instance with one): 2N + M. Otherwise there are at most N: 2N + M (N + 1).
        """
        n, m = self.num_customers, self.num_vehicles
        reveals = n if self.dynamic_ratio > 0 else 0
        return 2 * n + m * (reveals + 1)

    def at_size(self, num_customers: int | None = None, num_vehicles: int | None = None):
        """This distribution at one fixed size: N customers and M vehicles (default: the
        buffers'), every instance at that size (no size ranges), full neighbour buffers
        (K1 = M-1, K2 = N): what an evaluation at one size draws from."""
        n = self.num_customers if num_customers is None else num_customers
        m = self.num_vehicles if num_vehicles is None else num_vehicles
        return dataclasses.replace(
            self,
            num_customers=n,
            num_vehicles=m,
            max_k1=None,
            max_k2=None,
            num_customers_range=None,
            num_vehicles_range=None,
            fleet_ratio_range=None,
        )

    @property
    def mixed_sizes(self) -> bool:
        """Instances draw their own number of customers or vehicles (padding)."""
        ranges = (self.num_customers_range, self.num_vehicles_range, self.fleet_ratio_range)
        return any(r is not None for r in ranges)

    @property
    def fleet_factors(self) -> tuple[float, ...]:
        """Per-vehicle mean-speed factors f_m (all 1 for a homogeneous fleet)."""
        return self.speed_factors if self.speed_factors is not None else (1.0,) * self.num_vehicles


def is_int(x: object) -> bool:
    """A Python int that is not a bool."""
    return isinstance(x, int) and not isinstance(x, bool)


def is_finite(x: object) -> bool:
    """A finite Python int or float that is not a bool."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
