"""Distributions of the instance generator (SPEC section 1) over a few thousand instances.

`VRPTW.generate` is batched and jitted once per configuration; every test reads the same
module-level batches. Statistical checks use a fixed key (so they are deterministic) and
tolerances of several standard errors.
"""

from __future__ import annotations

import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvrp import VRPTW, EnvConfig, Instance

NUM_INSTANCES = 2000
CONFIGS = {
    # dynamic requests and a heterogeneous fleet (factor 0.4: the 0.1 V clip bites)
    "dynamic_hetero": EnvConfig(
        num_customers=200,
        num_vehicles=4,
        dynamic_ratio=0.5,
        speed_factors=(0.4, 1.0, 1.5, 2.0),
    ),
    # the defaults, more customers
    "static": EnvConfig(num_customers=200),
}
# Every configurable quantity away from its default.
CUSTOM = EnvConfig(
    num_customers=50,
    num_vehicles=3,
    horizon=200.0,
    mean_speed=2.0,
    speed_std=0.5,
    min_speed_ratio=0.5,
    grid_size=20,
    price=2.0,
    penalty=3.0,
    service_range=(5, 8),
    window_range=(10, 20),
    p_tw_choices=(0.0, 1.0),
    dynamic_ratio=1.0,
)
DUPLICATE = 7  # keys[DUPLICATE] is set equal to keys[0]


def make_keys(count: int) -> jax.Array:
    keys = jax.random.split(jax.random.key(2024), count)
    return jnp.concatenate([keys[:DUPLICATE], keys[:1], keys[DUPLICATE + 1 :]])


def config_of(name: str) -> EnvConfig:
    return CUSTOM if name == "custom" else CONFIGS[name]


@functools.cache
def generator(name: str):
    """`VRPTW.generate` over a batch of keys, jitted once per configuration: vmapped for
    the main configuration, `lax.map` for the others (it compiles about twice as fast on
    CPU; the values are the same)."""
    generate = VRPTW(config_of(name)).generate
    if name == "dynamic_hetero":
        return jax.jit(jax.vmap(generate))
    return jax.jit(lambda keys: jax.lax.map(generate, keys))


@functools.cache
def batch(name: str) -> Instance:
    return jax.device_get(generator(name)(make_keys(NUM_INSTANCES)))


def depot_distance(inst: Instance) -> np.ndarray:
    """[B, N] float64 distance from the depot."""
    rel = inst.customer_xy.astype(np.float64) - inst.depot_xy.astype(np.float64)[:, None, :]
    return np.hypot(rel[..., 0], rel[..., 1])


def ready_bound(inst: Instance, config: EnvConfig) -> np.ndarray:
    """[B, N] floor(max(t_max, 0)), t_max = H - dist(depot, j) / V - service, in float64."""
    t_max = config.horizon - depot_distance(inst) / config.mean_speed - inst.service
    return np.floor(np.maximum(t_max, 0.0))


def is_integer(x: np.ndarray) -> bool:
    return bool(np.all(x == np.round(x)))


def normal_cdf(z: float) -> float:
    return 0.5 * (1.0 + math.erf(z / math.sqrt(2.0)))


def normal_pdf(z: float) -> float:
    return math.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)


def clipped_normal_moments(mu: float, sigma: float, low: float) -> tuple[float, float, float]:
    """(mean, std, P[clipped]) of max(X, low), X ~ N(mu, sigma^2)."""
    a = (low - mu) / sigma
    cdf, pdf = normal_cdf(a), normal_pdf(a)
    mean = low * cdf + mu * (1 - cdf) + sigma * pdf
    second = (
        low * low * cdf
        + mu * mu * (1 - cdf)
        + 2 * mu * sigma * pdf
        + sigma * sigma * (1 - cdf + a * pdf)
    )
    return mean, math.sqrt(second - mean * mean), cdf


# ---------------------------------------------------------------------------- layout


@pytest.mark.parametrize("name", ["dynamic_hetero", "static", "custom"])
def test_instance_shapes_and_dtypes_match_the_contract(name):
    config = config_of(name)
    n, m = config.num_customers, config.num_vehicles
    one = jax.tree.map(lambda x: x[0], batch(name))
    assert isinstance(one, Instance)
    shapes = {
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
    for field, shape in shapes.items():
        value = getattr(one, field)
        chex.assert_shape(value, shape)
        expected = np.bool_ if field == "has_tw" else np.float32
        assert value.dtype == expected, f"{field}: {value.dtype}"
    chex.assert_tree_all_finite(one)


def test_same_key_gives_the_same_instance_and_different_keys_differ():
    inst = batch("dynamic_hetero")
    first = jax.tree.map(lambda x: x[0], inst)
    copy = jax.tree.map(lambda x: x[DUPLICATE], inst)
    jax.tree.map(np.testing.assert_array_equal, first, copy)
    # Apart from the duplicate, every instance is different (customer layouts).
    layouts = {inst.customer_xy[i].tobytes() for i in range(NUM_INSTANCES)}
    assert len(layouts) == NUM_INSTANCES - 1
    speeds = {inst.speed[i].tobytes() for i in range(NUM_INSTANCES)}
    assert len(speeds) == NUM_INSTANCES - 1


def test_an_instance_generated_alone_equals_its_row_of_the_batch():
    """`generate` is a function of its key only: unbatched (another program)
    it gives the batch's row for that key."""
    env = VRPTW(config_of("dynamic_hetero"))
    key = make_keys(NUM_INSTANCES)[3]
    alone = jax.jit(env.generate)(key)
    row = jax.tree.map(lambda x: x[3], batch("dynamic_hetero"))
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-5), alone, row)


# ---------------------------------------------------------------------------- positions


@pytest.mark.parametrize("name", ["dynamic_hetero", "static"])
def test_coordinates_are_integers_in_0_to_100(name):
    inst = batch(name)
    for xy in (inst.depot_xy, inst.customer_xy):
        assert is_integer(xy)
        assert xy.min() == 0 and xy.max() == 100
    values, counts = np.unique(inst.customer_xy, return_counts=True)
    np.testing.assert_array_equal(values, np.arange(101))
    expected = inst.customer_xy.size / 101
    assert np.abs(counts / expected - 1).max() < 0.05
    assert np.unique(inst.depot_xy).size == 101


# ---------------------------------------------------------------------------- windows


@pytest.mark.parametrize("name", ["dynamic_hetero", "static"])
def test_window_probability_is_drawn_once_per_instance_from_the_four_values(name):
    choices = np.array([0.25, 0.5, 0.75, 1.0])
    frac = batch(name).has_tw.mean(axis=1)  # [B], N = 200 customers each
    nearest = np.abs(frac[:, None] - choices[None, :]).argmin(axis=1)
    # Binomial(200, p) / 200 has std <= 0.036: every instance sits near one value.
    assert np.abs(frac - choices[nearest]).max() < 0.125
    share = np.bincount(nearest, minlength=4) / len(frac)
    assert share.min() > 0.2 and share.max() < 0.3, share  # U{..}: 1/4 each
    assert (frac[nearest == 3] == 1.0).all()  # p_TW = 1: every customer has a window
    for i, p in enumerate(choices):
        assert abs(frac[nearest == i].mean() - p) < 0.01


@pytest.mark.parametrize("name", ["dynamic_hetero", "static"])
def test_service_times_are_integers_10_to_30_all_values_occur(name):
    service = batch(name).service
    assert is_integer(service)
    values, counts = np.unique(service, return_counts=True)
    np.testing.assert_array_equal(values, np.arange(10, 31))
    assert np.abs(counts / (service.size / 21) - 1).max() < 0.05


@pytest.mark.parametrize("name", ["dynamic_hetero", "static"])
def test_ready_times_are_integers_up_to_the_latest_feasible_start(name):
    config = config_of(name)
    inst = batch(name)
    tw = inst.has_tw
    ready, hi = inst.ready[tw].astype(np.float64), ready_bound(inst, config)[tw]
    assert is_integer(ready)
    assert ready.min() == 0
    assert (ready <= hi).all(), "ready above floor(max(t_max, 0))"
    assert (ready == hi).any()  # the upper end is reachable
    # U(0, hi): E[ready] = hi / 2.
    assert abs((ready - hi / 2).mean()) < 0.01 * hi.mean()
    assert abs((ready / np.maximum(hi, 1)).mean() - 0.5) < 0.01


@pytest.mark.parametrize("name", ["dynamic_hetero", "static"])
def test_due_is_ready_plus_a_30_to_90_width_clipped_to_the_horizon(name):
    h = config_of(name).horizon
    inst = batch(name)
    tw = inst.has_tw
    ready, due = inst.ready[tw], inst.due[tw]
    assert is_integer(due)
    assert (due <= h).all() and (due >= ready).all()
    width = due - ready
    unclipped = due < h
    assert ((width[unclipped] >= 30) & (width[unclipped] <= 90)).all()
    np.testing.assert_array_equal(np.unique(width[unclipped]), np.arange(30, 91))
    clipped = ~unclipped
    assert clipped.any()
    assert (h - ready[clipped] <= 90).all(), "due clipped to H although ready + 90 < H"
    # A width below 30 only when clipped at H.
    assert (width[width < 30] == h - ready[width < 30]).all()


@pytest.mark.parametrize("name", ["dynamic_hetero", "static"])
def test_customers_without_a_window_have_ready_0_and_due_h(name):
    inst = batch(name)
    free = ~inst.has_tw
    assert free.any()
    assert (inst.ready[free] == 0).all()
    assert (inst.due[free] == config_of(name).horizon).all()


def test_prices_are_the_configured_price():
    assert (batch("static").price == 1.0).all()
    assert (batch("custom").price == 2.0).all()


# ---------------------------------------------------------------------------- speeds


@pytest.mark.parametrize("name", ["dynamic_hetero", "static"])
def test_speeds_are_clipped_normals_around_the_fleet_means(name):
    config = config_of(name)
    speed = batch(name).speed.astype(np.float64)  # [B, M, N+1]
    v = config.mean_speed
    low = config.min_speed_ratio * v
    assert (speed >= np.float32(low)).all()
    for vehicle, factor in enumerate(config.fleet_factors):
        values = speed[:, vehicle].ravel()
        mean, std, p_clip = clipped_normal_moments(v * factor, config.speed_std, low)
        assert abs(values.mean() - mean) < 3e-3, (vehicle, values.mean(), mean)
        assert abs(values.std() - std) < 3e-3, (vehicle, values.std(), std)
        clipped = np.mean(values == np.float32(low))
        assert abs(clipped - p_clip) < 3e-3, (vehicle, clipped, p_clip)
    if name == "dynamic_hetero":
        assert speed[:, 0].mean() - 0.4 > 0.004  # the clip visibly raises the mean (~0.006)
    else:
        assert abs(speed.mean() - 1.0) < 1e-3 and abs(speed.std() - 0.2) < 1e-3


def test_speeds_are_sampled_independently_per_vehicle_and_node():
    speed = batch("static").speed.astype(np.float64)  # [B, M, N+1]
    pairs = [((0, 0), (0, 1)), ((0, 0), (1, 0)), ((3, 5), (4, 7)), ((2, 0), (2, 200))]
    for (m1, n1), (m2, n2) in pairs:
        corr = np.corrcoef(speed[:, m1, n1], speed[:, m2, n2])[0, 1]
        assert abs(corr) < 0.1, (m1, n1, m2, n2, corr)
    assert np.unique(speed[0]).size > 0.99 * speed[0].size  # float32 ties are rare


# ---------------------------------------------------------------------------- reveals


def test_no_dynamic_requests_means_every_reveal_is_0():
    assert (batch("static").reveal == 0).all()


def test_reveal_times_are_integers_bounded_by_ready_or_half_the_horizon():
    config = config_of("dynamic_hetero")
    inst = batch("dynamic_hetero")
    reveal = inst.reveal
    assert is_integer(reveal) and reveal.min() == 0
    tw = inst.has_tw
    assert (reveal[tw] <= np.floor(inst.ready[tw])).all(), "reveal after the ready time"
    assert (reveal[~tw] <= math.floor(config.horizon / 2)).all()
    assert reveal[~tw].max() == math.floor(config.horizon / 2)


def test_about_half_of_the_customers_are_dynamic():
    config = config_of("dynamic_hetero")
    inst = batch("dynamic_hetero")
    tw = inst.has_tw
    # A dynamic customer's reveal is U(0, hi); it shows as reveal > 0 with prob hi/(hi+1).
    hi = np.where(tw, np.floor(inst.ready), math.floor(config.horizon / 2))
    expected = (0.5 * hi / (hi + 1)).mean()
    assert abs((inst.reveal > 0).mean() - expected) < 0.005
    # Without a window hi = 240: half the customers are dynamic, reveal mean ~ 120.
    free = inst.reveal[~tw]
    assert abs((free > 0).mean() - 0.5 * 240 / 241) < 0.01
    assert abs(free[free > 0].mean() - 120.5) < 1.5


# ---------------------------------------------------------------------------- config


def test_generator_follows_every_configured_range():
    config = CUSTOM
    inst = batch("custom")
    n = config.num_customers
    assert is_integer(inst.customer_xy) and inst.customer_xy.min() == 0
    assert inst.customer_xy.max() == config.grid_size and inst.depot_xy.max() <= config.grid_size
    np.testing.assert_array_equal(np.unique(inst.service), np.arange(5, 9))
    frac = inst.has_tw.mean(axis=1)
    assert set(np.unique(frac).tolist()) == {0.0, 1.0}  # p_TW in {0, 1}
    tw = inst.has_tw
    hi = ready_bound(inst, config)
    assert (inst.ready[tw] <= hi[tw]).all() and (inst.ready[~tw] == 0).all()
    width = (inst.due - inst.ready)[tw & (inst.due < config.horizon)]
    np.testing.assert_array_equal(np.unique(width), np.arange(10, 21))
    assert (inst.due[~tw] == config.horizon).all() and (inst.due <= config.horizon).all()
    mean, std, _ = clipped_normal_moments(2.0, 0.5, 1.0)
    assert (inst.speed >= 1.0).all()
    assert abs(inst.speed.mean() - mean) < 5e-3 and abs(inst.speed.std() - std) < 5e-3
    # dynamic_ratio 1: every customer is dynamic.
    reveal_hi = np.where(tw, np.floor(inst.ready), math.floor(config.horizon / 2))
    assert (inst.reveal <= reveal_hi).all()
    assert abs((inst.reveal > 0).mean() - (reveal_hi / (reveal_hi + 1)).mean()) < 0.01
    assert inst.speed.shape == (NUM_INSTANCES, config.num_vehicles, n + 1)
