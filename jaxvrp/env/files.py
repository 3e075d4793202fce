"""Real instances: Solomon-format and VRPLIB-format VRPTW files as an `EnvConfig` and an
`Instance` (SPEC section 7), read with the `vrplib` package.

Mapping (decisions where the formats and the spec are silent):
- node 0 of the file (VRPLIB: its single depot) is the depot; the other nodes, in file
  order, are customers 1..N; coordinates and times are taken as given (distance units are
  km, time units minutes, one unit of distance per unit of time at the mean speed 1);
- the horizon H is the depot's due time; a customer's window is [ready, due] on the
  arrival (as in the environment); `has_tw` marks a window narrower than [0, H];
- the depot's window must start at 0 and every customer's lie inside [0, H]; service
  times as given; every customer is known at t = 0 (reveal 0) with the
  configured price; demands and vehicle capacity are ignored (the problem has none), and
  so is the file's vehicle count: `num_vehicles` is the caller's;
- travel speeds: exactly the mean speed with `speed_std` 0 (deterministic travel), else
  N(1, speed_std^2) per (vehicle, destination node), clipped below at 0.1, from `key`;
- `grid_size` of the returned config: the largest coordinate rounded up (it scales no
  policy trained elsewhere: `jaxvrp.eval` keeps a policy's training scales).
Anything the environment cannot represent (windows past the horizon, two depots,
non-Euclidean VRPLIB distances, ...) stops with a `ValueError` naming the file.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.types import Instance


def _format_of(path: Path, text: str) -> str:
    upper = text.upper()
    if "NODE_COORD_SECTION" in upper:
        return "vrplib"
    if "CUSTOMER" in upper and "VEHICLE" in upper:
        return "solomon"
    raise ValueError(
        f"{path}: neither a Solomon file (VEHICLE and CUSTOMER sections) nor a VRPLIB "
        "file (NODE_COORD_SECTION)"
    )


def read_instance(
    path: str | os.PathLike,
    num_vehicles: int,
    speed_std: float = 0.0,
    key: jax.Array | None = None,
    buffers: tuple[int, int] | None = None,
    **config_overrides,
) -> tuple[EnvConfig, Instance]:
    """(env_config, instance) of a Solomon or VRPLIB VRPTW file (module docstring for the
    mapping). `config_overrides` set other `EnvConfig` fields (price, penalty, ...).
    `buffers` (N, M): the instance padded into buffers of N customers and M vehicles
    (`jaxvrp.env.padding`; the file's n <= N and `num_vehicles` <= M), with the config's
    N and M those buffers, so that files of different sizes and generated instances
    share one compiled program where the rest of their configs agree (a file's horizon
    is its own). A missing, malformed or unrepresentable file raises
    `ValueError` naming the file and what is wrong; so does `speed_std` > 0 without a
    `key`, or buffers smaller than the file."""
    import vrplib

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    if not (isinstance(speed_std, (int, float)) and math.isfinite(speed_std) and speed_std >= 0):
        raise ValueError(f"speed_std must be a finite number >= 0; got {speed_std!r}")
    if speed_std > 0 and key is None:
        raise ValueError("speed_std > 0 needs a PRNG key to draw the travel speeds")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file") from None
    fmt = _format_of(path, text)
    try:
        data = vrplib.read_instance(path, instance_format=fmt, compute_edge_weights=False)
    except Exception as e:  # vrplib raises many kinds on malformed input
        raise ValueError(
            f"{path}: cannot be read as a {fmt} file ({type(e).__name__}: {e})"
        ) from None

    def field(name: str, shape_tail: tuple[int, ...]) -> np.ndarray:
        if name not in data:
            raise ValueError(
                f"{path}: no {name} data (a VRPTW file needs coordinates, "
                "time windows and service times)"
            )
        try:
            x = np.asarray(data[name], np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: {name} is not numeric") from None
        if x.ndim != 1 + len(shape_tail) or x.shape[1:] != shape_tail:
            raise ValueError(f"{path}: {name} has shape {x.shape}, expected [nodes, *{shape_tail}]")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{path}: {name} holds a non-finite value")
        return x

    weights = str(data.get("edge_weight_type", "EUC_2D")).upper()
    if weights != "EUC_2D":
        raise ValueError(
            f"{path}: EDGE_WEIGHT_TYPE {weights}; the environment's travel times are "
            "Euclidean distances between the coordinates (EUC_2D only)"
        )
    xy = field("node_coord", (2,))
    tw = field("time_window", (2,))
    service = field("service_time", ())
    nodes = xy.shape[0]
    if tw.shape[0] != nodes or service.shape[0] != nodes:
        raise ValueError(
            f"{path}: {nodes} coordinates but {tw.shape[0]} time windows and "
            f"{service.shape[0]} service times"
        )
    depots = np.atleast_1d(np.asarray(data.get("depot", [0]))).astype(int)
    if depots.size != 1:
        raise ValueError(f"{path}: {depots.size} depots; the environment has one")
    d = int(depots[0])
    if not 0 <= d < nodes:
        raise ValueError(f"{path}: depot index {d} outside the {nodes} nodes")
    order = [d] + [i for i in range(nodes) if i != d]
    xy, tw, service = xy[order], tw[order], service[order]
    if nodes < 2:
        raise ValueError(f"{path}: no customers (a depot only)")
    horizon = float(tw[0, 1])
    if horizon <= 0:
        raise ValueError(f"{path}: the depot's due time (the horizon) must be > 0; got {horizon}")
    if tw[0, 0] != 0:
        raise ValueError(
            f"{path}: the depot's ready time is {tw[0, 0]}; the environment starts every "
            "vehicle at t = 0 (a depot ready time must be 0)"
        )
    ready, due = tw[1:, 0], tw[1:, 1]
    bad = np.flatnonzero((ready < 0) | (due < ready) | (due > horizon))
    if bad.size:
        j = int(bad[0]) + 1
        raise ValueError(
            f"{path}: customer {j} has the window [{ready[j - 1]}, {due[j - 1]}]; windows "
            f"need 0 <= ready <= due <= the horizon {horizon} (the depot's due time)"
        )
    bad = np.flatnonzero(service[1:] < 0)
    if bad.size:
        raise ValueError(f"{path}: customer {int(bad[0]) + 1} has a negative service time")
    n = nodes - 1
    grid = max(1, math.ceil(float(np.max(np.abs(xy)))))
    fixed = {"num_customers", "num_vehicles", "horizon", "speed_std", "dynamic_ratio"}
    if fixed & set(config_overrides) or "speed_factors" in config_overrides:
        raise ValueError(
            f"read_instance: {sorted((fixed | {'speed_factors'}) & set(config_overrides))} come "
            "from the file and the arguments, not from overrides"
        )
    try:
        config = EnvConfig(
            num_customers=n,
            num_vehicles=num_vehicles,
            horizon=horizon,
            speed_std=float(speed_std),
            dynamic_ratio=0.0,
            **{"grid_size": grid, **config_overrides},
        )
    except (ValueError, TypeError) as e:
        raise ValueError(f"{path}: {e}") from None
    v = config.mean_speed
    if speed_std > 0:
        noise = np.asarray(jax.random.normal(key, (num_vehicles, n + 1)), np.float64)
        speed = np.maximum(v + speed_std * noise, config.min_speed_ratio * v)
    else:
        speed = np.full((num_vehicles, n + 1), v)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    instance = Instance(
        depot_xy=f32(xy[0]),
        customer_xy=f32(xy[1:]),
        ready=f32(ready),
        due=f32(due),
        service=f32(service[1:]),
        has_tw=jnp.asarray((ready > 0) | (due < horizon)),
        price=jnp.full((n,), config.price, jnp.float32),
        reveal=jnp.zeros((n,), jnp.float32),
        speed=f32(speed),
    )
    if buffers is not None:
        ok = isinstance(buffers, (tuple, list)) and len(buffers) == 2
        if not ok or not all(isinstance(b, int) and not isinstance(b, bool) for b in buffers):
            raise ValueError(f"buffers must be a pair of ints (N, M); got {buffers!r}")
        n_buf, m_buf = buffers
        if n_buf < n or m_buf < num_vehicles:
            raise ValueError(
                f"{path}: buffers (N, M) = {tuple(buffers)} are smaller than the instance "
                f"({n} customers, {num_vehicles} vehicles)"
            )
        from jaxvrp.env.padding import pad_instance

        instance = pad_instance(instance, n_buf, m_buf)
        config = dataclasses.replace(config, num_customers=n_buf, num_vehicles=m_buf)
    return config, instance
