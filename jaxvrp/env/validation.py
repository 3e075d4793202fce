"""`validate_instance`: the checks of an `Instance` built by hand, outside `jit`.

`VRPTW.init` runs them on a concrete instance (eagerly, outside `jit`) and checks only
the shapes and the sizes of a traced one, since nothing can be raised inside `jit`. There
the values are taken as given (the dynamics have no rule for an impossible instance),
and what holds is what the rules guarantee for any input: the episode ends within
`EnvConfig.max_steps` decisions with a finite total reward within the bounds of rule 5
([-n, n] at price and penalty 1). A NaN or infinite time or coordinate, or a speed
<= 0, makes travel times NaN or infinite: a vehicle sent along one is free again only
at an infinite or NaN time, which ends its part of the episode, and the customers left
unserved expire with the penalty at the end, as always. A window past the horizon
changes nothing (no vehicle is free after the horizon). Only the present customers and
vehicles are checked (padding data is never read, `jaxvrp.env.padding`).
"""

from __future__ import annotations

import jax
import numpy as np

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.types import Instance

FLOAT_FIELDS = ("depot_xy", "customer_xy", "ready", "due", "service", "price", "reveal", "speed")


def instance_shapes(config: EnvConfig) -> dict[str, tuple[int, ...]]:
    """The shape of each field of a single instance of `config`."""
    n, m = config.num_customers, config.num_vehicles
    return {
        "depot_xy": (2,),
        "customer_xy": (n, 2),
        "ready": (n,),
        "due": (n,),
        "service": (n,),
        "has_tw": (n,),
        "price": (n,),
        "reveal": (n,),
        "speed": (m, n + 1),
    }


def check_shapes(config: EnvConfig, instance: Instance) -> None:
    """`ValueError` naming the first field whose shape is not `instance_shapes`'s."""
    if not isinstance(instance, Instance):
        raise ValueError(f"instance must be a jaxvrp.Instance; got {type(instance).__name__}")
    n, m = config.num_customers, config.num_vehicles
    for name, shape in instance_shapes(config).items():
        got = tuple(np.shape(getattr(instance, name)))
        if got != shape:
            raise ValueError(
                f"instance.{name} must have shape {shape} for N={n}, M={m} "
                f"(a single instance; vmap init for batches); got {got}"
            )


def is_concrete(instance: Instance) -> bool:
    """No field is traced (the instance's values can be read)."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(instance))


def validate_instance(config: EnvConfig, instance: Instance) -> None:
    """Raises `ValueError` naming the field (and the first customer or vehicle) unless
    `instance` is one the environment of `config` can play: the shapes of
    `instance_shapes`, sizes in their buffers, every float finite, travel speeds > 0,
    due times <= the horizon, service times >= 0. Windows that are already over (a due
    time before the ready time or before 0) and reveal times at or past the horizon are
    valid: the dynamics say what happens to those customers (they expire, or never
    appear). Outside `jit` only (a traced instance raises `ValueError` too);
    `VRPTW.init` calls it on concrete instances. Reads only the present customers and
    vehicles."""
    from jaxvrp.env.padding import check_sizes

    check_shapes(config, instance)
    if not is_concrete(instance):
        raise ValueError("validate_instance reads the instance's values: call it outside jit")
    check_sizes(instance)
    n_buf, m_buf = config.num_customers, config.num_vehicles
    n = n_buf if instance.num_customers is None else int(instance.num_customers)
    m = m_buf if instance.num_vehicles is None else int(instance.num_vehicles)
    rows = {
        "depot_xy": np.asarray(instance.depot_xy, np.float64),
        "customer_xy": np.asarray(instance.customer_xy, np.float64)[:n],
        "ready": np.asarray(instance.ready, np.float64)[:n],
        "due": np.asarray(instance.due, np.float64)[:n],
        "service": np.asarray(instance.service, np.float64)[:n],
        "price": np.asarray(instance.price, np.float64)[:n],
        "reveal": np.asarray(instance.reveal, np.float64)[:n],
        # towards the depot and the present customers, for the present vehicles
        "speed": np.asarray(instance.speed, np.float64)[:m, : n + 1],
    }

    def first(name: str, bad: np.ndarray, rule: str) -> None:
        if not bad.any():
            return
        index = np.argwhere(bad)[0]
        value = rows[name][tuple(index)]
        if name == "speed":
            where = f"vehicle {index[0]} towards node {index[1]}"
        elif name == "depot_xy":
            where = "the depot"
        else:
            where = f"customer {index[0] + 1}"
        raise ValueError(f"instance.{name} must be {rule}; {where} has {value}")

    for name in FLOAT_FIELDS:
        first(name, ~np.isfinite(rows[name]), "finite")
    h = config.horizon
    first("speed", rows["speed"] <= 0, "> 0 (km/min)")
    first("due", rows["due"] > h, f"<= the horizon {h} (a window past the horizon)")
    first("service", rows["service"] < 0, ">= 0 (the clock never runs back)")
