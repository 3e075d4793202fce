"""Real instances: Solomon-format and VRPLIB-format VRPTW files as an `EnvConfig` and an
`Instance` (`read_instance`), read by a strict parser of their own that names the line of
anything wrong.

Mapping (decisions where the formats are silent):
- node 0 of the file (VRPLIB: its single depot) is the depot; the other nodes, in file
  order, are customers 1..N; coordinates and times are taken as given (distance units are
  km, time units minutes, one unit of distance per unit of time at the mean speed 1);
- the horizon H is the depot's due time; a customer's window is [ready, due] on the
  arrival (as in the environment); `has_tw` marks a window narrower than [0, H];
- the depot's window must start at 0 and every customer's lie inside [0, H]; service
  times as given, >= 0; coordinates >= 0 (the environment's positions lie in
  [0, grid_size]: translate a file with negative ones); every customer is known at t = 0
  (reveal 0) with the configured price; demands and vehicle capacity are ignored (the
  problem has none); the fleet is the caller's `num_vehicles`, else the file's own
  (a Solomon file's VEHICLE NUMBER, a VRPLIB file's `VEHICLES` entry);
- travel speeds: exactly the mean speed with `speed_std` 0 (deterministic travel), else
  N(1, speed_std^2) per (vehicle, destination node), clipped below at 0.1, from `key`;
- `grid_size` of the returned config: the largest coordinate rounded up (it scales no
  policy trained elsewhere: `jaxvrp.eval` keeps a policy's training scales).

What the parser accepts: Solomon files with a `CUSTOMER` section whose rows (after its
`CUST NO.` header line, if any) hold exactly seven numbers, customer numbers 0, 1, 2, ... in order;
VRPLIB files with `DIMENSION`, `EDGE_WEIGHT_TYPE : EUC_2D` (or none), and the
`NODE_COORD_SECTION`, `TIME_WINDOW_SECTION`, `SERVICE_TIME_SECTION` (and optionally
`DEMAND_SECTION`, `DEPOT_SECTION`) each with DIMENSION rows of node ids 1..DIMENSION in
order. Every number must be finite and within +-1e9 (`MAX_ABS`). Anything else, and
anything the environment cannot represent (windows past the horizon, two depots,
non-Euclidean distances, a depot only, ...), stops with a `ValueError` naming the file
and, where there is one, the line. Files of any size are read in one pass (10,000
customers in well under a second).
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
from jaxvrp.shipped import instance_path

# The largest magnitude a number in a file may have: the environment computes in float32
# (about 7 significant digits), where 1e9 minutes or km already resolve to about 100.
MAX_ABS = 1e9


class _File:
    """A file's lines and the errors that name it."""

    def __init__(self, path: Path, text: str):
        self.path = path
        self.lines = text.splitlines()

    def error(self, line: int | None, msg: str) -> ValueError:
        where = f"{self.path}" if line is None else f"{self.path}, line {line}"
        return ValueError(f"{where}: {msg}")

    def numbers(self, i: int, count: int | None, what: str) -> list[float]:
        """The finite numbers of line index `i` (`count` of them unless None)."""
        tokens = self.lines[i].split()
        if count is not None and len(tokens) != count:
            raise self.error(i + 1, f"{what} needs {count} numbers; got {len(tokens)}: "
                             f"{self.lines[i].strip()!r}")  # fmt: skip
        out = []
        for t in tokens:
            try:
                x = float(t)
            except ValueError:
                raise self.error(i + 1, f"{t!r} is not a number ({what})") from None
            if not math.isfinite(x):
                raise self.error(i + 1, f"{t!r} is not a finite number ({what})")
            if abs(x) > MAX_ABS:
                raise self.error(
                    i + 1, f"{t!r} is beyond +-{MAX_ABS:g}: the environment computes in "
                    f"float32, which cannot represent such times and distances ({what})",
                )  # fmt: skip
            out.append(x)
        return out


def _format_of(f: _File) -> str:
    upper = [line.strip().upper() for line in f.lines]
    if any(line.startswith("NODE_COORD_SECTION") for line in upper):
        return "vrplib"
    if "CUSTOMER" in upper and "VEHICLE" in upper:
        return "solomon"
    raise f.error(
        None,
        "neither a Solomon file (VEHICLE and CUSTOMER sections) nor a VRPLIB file "
        "(NODE_COORD_SECTION)",
    )


def _file_fleet(f: _File, fmt: str) -> int | None:
    """The fleet size the file states (Solomon: the first number after the VEHICLE line;
    VRPLIB: `VEHICLES : m`), None if it states none; `ValueError` if it is not an
    integer >= 1."""
    upper = [line.strip().upper() for line in f.lines]
    found: tuple[str, int] | None = None
    if fmt == "solomon":
        start = upper.index("VEHICLE")
        for i in range(start + 1, len(f.lines)):
            if upper[i] == "CUSTOMER":
                break
            tokens = upper[i].split()
            if tokens and tokens[0].lstrip("+-").replace(".", "", 1).isdigit():
                found = (tokens[0], i + 1)
                break
    else:
        for i, line in enumerate(upper):
            if line.endswith("_SECTION"):
                break
            key, _, value = line.partition(":")
            if key.strip() == "VEHICLES":
                found = (value.strip(), i + 1)
                break
    if found is None:
        return None
    text, line = found
    if not (text.isdigit() and int(text) >= 1):
        raise f.error(line, f"the fleet size {text!r} is not an integer >= 1")
    return int(text)


def _node_id(f: _File, i: int, x: float, expected: int, what: str) -> None:
    if x != expected:
        raise f.error(i + 1, f"{what} number {x:g} where {expected} was expected (numbers "
                      "run 0, 1, 2, ... in order, each once)" if what == "customer" else
                      f"{what} row for node {x:g} where node {expected} was expected (rows "
                      "run 1..DIMENSION in order, each once)")  # fmt: skip


def _read_solomon(f: _File):
    """(xy [n+1, 2], windows [n+1, 2], service [n+1], line of each node)."""
    # The table starts after the CUSTOMER line and its column header ("CUST NO. ...").
    upper = [line.strip().upper() for line in f.lines]
    header = upper.index("CUSTOMER")
    nonblank = [i for i in range(header + 1, len(f.lines)) if upper[i]]
    if nonblank and upper[nonblank[0]].startswith("CUST"):
        header = nonblank[0]
    rows, lines = [], []
    for i in range(header + 1, len(f.lines)):
        if not f.lines[i].strip():
            continue
        nums = f.numbers(i, 7, "a customer row (number, x, y, demand, ready, due, service)")
        _node_id(f, i, nums[0], len(rows), "customer")
        rows.append(nums)
        lines.append(i + 1)
    if not rows:
        raise f.error(None, "the customer table is empty")
    a = np.asarray(rows, np.float64)
    return a[:, 1:3], a[:, 4:6], a[:, 6], lines, 0


def _read_vrplib(f: _File):
    """(xy [n+1, 2], windows [n+1, 2], service [n+1], line of each node, depot index)."""
    spec, sections, current = {}, {}, None
    for i, raw in enumerate(f.lines):
        line = raw.strip()
        if not line:
            continue
        head = line.split()[0].rstrip(":").upper()
        if head == "EOF":
            break
        if head.endswith("_SECTION"):
            if head in sections:
                raise f.error(i + 1, f"a second {head}")
            current = sections[head] = []
            continue
        if current is None:
            if ":" not in line:
                raise f.error(i + 1, f"expected 'KEY : value' before the sections; got {line!r}")
            key, value = line.split(":", 1)
            spec[key.strip().upper()] = (value.strip(), i + 1)
            continue
        current.append(i)
    if "DIMENSION" not in spec:
        raise f.error(None, "no DIMENSION")
    dim_text, dim_line = spec["DIMENSION"]
    try:
        dim = int(dim_text)
    except ValueError:
        raise f.error(dim_line, f"DIMENSION {dim_text!r} is not an integer") from None
    if dim < 1:
        raise f.error(dim_line, f"DIMENSION must be >= 1; got {dim}")
    weights = spec.get("EDGE_WEIGHT_TYPE", ("EUC_2D", None))[0].upper()
    if weights != "EUC_2D":
        raise f.error(
            spec["EDGE_WEIGHT_TYPE"][1],
            f"EDGE_WEIGHT_TYPE {weights}; the environment's travel times are Euclidean "
            "distances between the coordinates (EUC_2D only)",
        )

    def table(name: str, width: int, required: bool = True) -> np.ndarray | None:
        if name not in sections:
            if not required:
                return None
            raise f.error(None, f"no {name} (a VRPTW file needs coordinates, time windows "
                          "and service times)")  # fmt: skip
        rows = sections[name]
        if len(rows) != dim:
            where = f"lines {rows[0] + 1}-{rows[-1] + 1}" if rows else "no rows"
            raise f.error(None, f"DIMENSION is {dim} but {name} has {len(rows)} rows ({where})")
        out = []
        for j, i in enumerate(rows):
            nums = f.numbers(i, 1 + width, f"a {name} row (node id and {width} numbers)")
            _node_id(f, i, nums[0], j + 1, name)
            out.append(nums[1:])
        return np.asarray(out, np.float64).reshape(dim, width)

    xy = table("NODE_COORD_SECTION", 2)
    tw = table("TIME_WINDOW_SECTION", 2)
    service = table("SERVICE_TIME_SECTION", 1)[:, 0]
    table("DEMAND_SECTION", 1, required=False)  # checked, then ignored
    depot = 0
    if "DEPOT_SECTION" in sections:
        ids = []
        for i in sections["DEPOT_SECTION"]:
            for x in f.numbers(i, None, "DEPOT_SECTION"):
                if x == -1:
                    break
                ids.append((x, i + 1))
        if len(ids) != 1:
            raise f.error(None, f"{len(ids)} depots in DEPOT_SECTION; the environment has one")
        ((x, line),) = ids
        if x != int(x) or not 1 <= x <= dim:
            raise f.error(line, f"depot {x:g} is not a node id 1..{dim}")
        depot = int(x) - 1
    lines = [sections["NODE_COORD_SECTION"][j] + 1 for j in range(dim)]
    return xy, tw, service, lines, depot


def file_fleet(path: str | os.PathLike) -> int | None:
    """The fleet size a Solomon or VRPLIB file states (a shipped name resolves as in
    `read_instance`), None if it states none; `ValueError` for a file that cannot be
    read or a fleet that is not an integer >= 1."""
    path = instance_path(path)
    f = _File(path, _text_of(path))
    return _file_fleet(f, _format_of(f))


def _text_of(path: Path) -> str:
    """The file's text; `ValueError` naming it if it is missing or not text."""
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file (not UTF-8)") from None
    except OSError as e:
        raise ValueError(f"{path}: cannot be read ({e})") from None
    if "\x00" in text:
        raise ValueError(f"{path}: not a text file (it holds NUL bytes)")
    return text


def read_instance(
    path: str | os.PathLike,
    num_vehicles: int | None = None,
    speed_std: float = 0.0,
    key: jax.Array | None = None,
    buffers: tuple[int, int] | None = None,
    **config_overrides,
) -> tuple[EnvConfig, Instance]:
    """(env_config, instance) of a Solomon or VRPLIB VRPTW file (module docstring for the
    mapping): `path` a file, or the name of one that ships with jaxvrp ("R101",
    "RC101": `jaxvrp.shipped`) when no file of that name exists. `num_vehicles`: the
    fleet M; `None` takes the file's own (`ValueError` if it states none).
    `config_overrides` set other `EnvConfig` fields (price, penalty, ...).
    `buffers` (N, M): the instance padded into buffers of N customers and M vehicles
    (`jaxvrp.env.padding`; the file's n <= N and `num_vehicles` <= M), with the config's
    N and M those buffers, so that files of different sizes and generated instances
    share one compiled program where the rest of their configs agree (a file's horizon
    is its own). A missing, malformed or unrepresentable file raises
    `ValueError` naming the file and what is wrong; so does `speed_std` > 0 without a
    `key`, or buffers smaller than the file."""
    path = instance_path(path)
    if not (isinstance(speed_std, (int, float)) and math.isfinite(speed_std) and speed_std >= 0):
        raise ValueError(f"speed_std must be a finite number >= 0; got {speed_std!r}")
    if speed_std > 0 and key is None:
        raise ValueError("speed_std > 0 needs a PRNG key to draw the travel speeds")
    f = _File(path, _text_of(path))
    fmt = _format_of(f)
    xy, tw, service, lines, d = _read_solomon(f) if fmt == "solomon" else _read_vrplib(f)
    if num_vehicles is None:
        num_vehicles = _file_fleet(f, fmt)
        if num_vehicles is None:
            raise f.error(None, "states no fleet size (no VEHICLE number, no VEHICLES "
                          "entry): give num_vehicles")  # fmt: skip
    nodes = xy.shape[0]
    order = [d] + [i for i in range(nodes) if i != d]
    xy, tw, service = xy[order], tw[order], service[order]
    lines = [lines[i] for i in order]
    if nodes < 2:
        raise f.error(lines[0], "no customers (a depot only)")
    horizon = float(tw[0, 1])
    if horizon <= 0:
        raise f.error(lines[0], f"the depot's due time (the horizon) must be > 0; got {horizon}")
    if tw[0, 0] != 0:
        raise f.error(
            lines[0],
            f"the depot's ready time is {tw[0, 0]}; the environment starts every vehicle at "
            "t = 0 (a depot ready time must be 0)",
        )
    bad = np.flatnonzero(np.any(xy < 0, axis=1))
    if bad.size:
        j = int(bad[0])
        raise f.error(
            lines[j],
            f"{'the depot' if j == 0 else f'customer {j}'} has the coordinates "
            f"({xy[j, 0]:g}, {xy[j, 1]:g}); coordinates must be >= 0 (positions lie in "
            "[0, grid_size]: translate the file's coordinates)",
        )
    ready, due = tw[1:, 0], tw[1:, 1]
    bad = np.flatnonzero((ready < 0) | (due < ready) | (due > horizon))
    if bad.size:
        j = int(bad[0]) + 1
        raise f.error(
            lines[j],
            f"customer {j} has the window [{ready[j - 1]}, {due[j - 1]}]; windows need "
            f"0 <= ready <= due <= the horizon {horizon} (the depot's due time)",
        )
    bad = np.flatnonzero(service[1:] < 0)
    if bad.size:
        j = int(bad[0]) + 1
        raise f.error(lines[j], f"customer {j} has a negative service time ({service[j]:g})")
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
