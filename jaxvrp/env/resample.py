"""What no vehicle can know yet, redrawn: `resample_unknown` (the futures a lookahead
plans on, `jaxvrp.eval.lookahead`).

At `state.time` the state holds two kinds of facts no vehicle has: the speed of every
leg not yet driven (a leg is a (vehicle, destination node) pair, `Instance.speed`) and
the attributes of every HIDDEN customer (a dynamic request not yet revealed). Both are
redrawn here from the generator's distributions (`generate_instance`), given what is known:

- Speeds. Every (vehicle, node) leg the vehicle has not driven (`State.visited_by`,
  `State.returned` record the driven ones) gets a fresh N(V f_m, speed_std^2) draw
  clipped at `min_speed_ratio` V (`sample_speeds`, the generator's own draw); driven
  legs and padding keep theirs.
- Hidden customers. Their number is known (their slots stay HIDDEN); each gets a new
  position, service time, window and reveal time drawn from the generator's
  distribution of a dynamic request conditioned on the one thing known of it: its
  reveal time is after `state.time`. p_TW is unknown (it is not part of the instance):
  each call draws it from its posterior given the windows of the customers already
  known (a binomial likelihood on the prior U{p_TW choices}; that the hidden ones are
  still hidden is left out of it). The condition is met by sampling-importance-
  resampling: `HIDDEN_PROPOSALS` draws per customer from the prior, the TW ones with
  their ready time proposed in (floor(t), t_max] so that a reveal after t is possible,
  each weighted by its exact likelihood ratio (the chance of its reveal time being
  after t over the proposal's), and one chosen in proportion to its weight; its reveal
  time is then uniform over the values after t. When no proposal can be revealed after
  t (late in the day, when only a customer near the depot with a short service still
  can), the customer is placed at the depot with the shortest service, which always can.
  With `dynamic_ratio` 0 there are no hidden customers (`VRPTW.init` refuses reveal
  times > 0 then), and this part is left out of the compiled program.

Everything drawn is a function of the key and of what is known (the clock, the depot,
the known customers, the driven legs), never of the values it replaces: two states that
differ only in what is unknown give the same resampled state for the same key.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxvrp.env.constants import ABSENT, HIDDEN
from jaxvrp.env.dynamics import VRPTW
from jaxvrp.env.generator import sample_speeds
from jaxvrp.env.padding import present_vehicles
from jaxvrp.env.types import State

# Proposals per hidden customer in the sampling-importance-resampling draw.
HIDDEN_PROPOSALS = 16


def driven_legs(state: State) -> jax.Array:
    """[M, N+1] bool: the (vehicle, node) legs the vehicle has driven (its speed there
    is known): column 0 the depot (`State.returned`), column j the customer j's visitor
    (`State.visited_by`)."""
    m = state.vehicle_node.shape[0]
    to_customer = state.visited_by[None, :] == jnp.arange(m, dtype=jnp.int32)[:, None]
    return jnp.concatenate([state.returned[:, None], to_customer], axis=1)


def resample_unknown(env: VRPTW, state: State, key: jax.Array) -> State:
    """`state` with everything no vehicle can know at `state.time` redrawn (the speed
    of every leg not yet driven, every HIDDEN customer's attributes, conditioned on its
    reveal time being after `state.time`) and all else unchanged; the module docstring
    gives the distributions. Single-instance, pure, jit- and vmap-able. Consumes `key`.
    """
    cfg = env.config
    inst = state.instance
    speed_key, customer_key = jax.random.split(key)
    fresh = sample_speeds(cfg, speed_key)
    keep = driven_legs(state) | ~present_vehicles(inst)[:, None]
    keep = keep | jnp.concatenate([jnp.zeros((1,), bool), state.status == ABSENT])[None, :]
    inst = inst.replace(speed=jnp.where(keep, inst.speed, fresh))
    if cfg.dynamic_ratio > 0:
        inst = _redraw_hidden(env, state.replace(instance=inst), customer_key)
    return state.replace(instance=inst)


def _redraw_hidden(env: VRPTW, state: State, key: jax.Array):
    """The instance with every HIDDEN customer's attributes redrawn (module docstring)."""
    cfg = env.config
    inst = state.instance
    n, h, v, grid = cfg.num_customers, cfg.horizon, cfg.mean_speed, cfg.grid_size
    s_lo, s_hi = cfg.service_range
    w_lo, w_hi = cfg.window_range
    hidden = state.status == HIDDEN
    p_key, key = jax.random.split(key)
    known = (state.status != HIDDEN) & (state.status != ABSENT)
    p_tw = _posterior_p_tw(cfg, inst.has_tw, known, p_key)

    t_floor = jnp.floor(state.time)
    shape = (n, HIDDEN_PROPOSALS)
    keys = jax.random.split(key, 8)
    xy = jax.random.randint(keys[0], (*shape, 2), 0, grid + 1).astype(jnp.float32)
    service = jax.random.randint(keys[1], shape, s_lo, s_hi + 1).astype(jnp.float32)
    has_tw = jax.random.bernoulli(keys[2], p_tw, shape)
    depot_dist = jnp.linalg.norm(xy - inst.depot_xy, axis=-1)
    ready_hi = jnp.floor(jnp.maximum(h - depot_dist / v - service, 0.0))
    # TW proposals: ready ~ U(floor(t) + 1, ready_hi) (when that is not empty), weighted
    # by P(ready) P(reveal > t | ready) / proposal = (hi - T) / (hi + 1) * (r - T) / (r + 1).
    span = ready_hi - t_floor
    ready = t_floor + 1 + jnp.floor(jax.random.uniform(keys[3], shape) * jnp.maximum(span, 1.0))
    w_tw = jnp.where(span >= 1, span / (ready_hi + 1) * (ready - t_floor) / (ready + 1), 0.0)
    # No-window proposals: reveal ~ U(0, floor(H / 2)) after t with chance (Hh - T) / (Hh + 1).
    half = jnp.floor(h / 2)
    w_free = jnp.where(half > t_floor, (half - t_floor) / (half + 1), 0.0)
    weight = jnp.where(has_tw, w_tw, w_free)
    log_w = jnp.where(weight > 0, jnp.log(jnp.maximum(weight, 1e-30)), -jnp.inf)
    pick = jnp.argmax(log_w + jax.random.gumbel(keys[4], shape), axis=-1)  # [N]
    feasible = jnp.any(weight > 0, axis=-1)
    take = lambda x: jnp.take_along_axis(x, pick[:, None], axis=1)[:, 0]  # noqa: E731

    # The fallback, always possible for a customer still hidden: at the depot, the
    # shortest service, a window opening after t.
    fb_hi = jnp.floor(jnp.maximum(h - s_lo, 0.0))
    fb_ready = (
        t_floor
        + 1
        + jnp.floor(jax.random.uniform(keys[5], (n,)) * jnp.maximum(fb_hi - t_floor, 1.0))
    )
    picked_xy = jnp.take_along_axis(xy, pick[:, None, None], axis=1)[:, 0]
    c_xy = jnp.where(feasible[:, None], picked_xy, inst.depot_xy)
    c_service = jnp.where(feasible, take(service), float(s_lo))
    c_tw = jnp.where(feasible, take(has_tw), True)
    c_ready = jnp.where(feasible, jnp.where(c_tw, take(ready), 0.0), fb_ready)
    width = jax.random.randint(keys[6], (n,), w_lo, w_hi + 1).astype(jnp.float32)
    c_due = jnp.where(c_tw, jnp.minimum(c_ready + width, h), h)
    # Reveal ~ U(floor(t) + 1, hi): hi = floor(ready) with a window, floor(H / 2) without.
    reveal_hi = jnp.where(c_tw, jnp.floor(c_ready), half)
    c_reveal = (
        t_floor
        + 1
        + jnp.floor(jax.random.uniform(keys[7], (n,)) * jnp.maximum(reveal_hi - t_floor, 1.0))
    )
    return inst.replace(
        customer_xy=jnp.where(hidden[:, None], c_xy, inst.customer_xy),
        ready=jnp.where(hidden, c_ready, inst.ready),
        due=jnp.where(hidden, c_due, inst.due),
        service=jnp.where(hidden, c_service, inst.service),
        has_tw=jnp.where(hidden, c_tw, inst.has_tw),
        price=jnp.where(hidden, jnp.float32(cfg.price), inst.price),
        reveal=jnp.where(hidden, c_reveal, inst.reveal),
    )


def _posterior_p_tw(cfg, has_tw: jax.Array, known: jax.Array, key: jax.Array) -> jax.Array:
    """[] p_TW drawn from its posterior over `cfg.p_tw_choices` given the windows of the
    `known` customers (a uniform prior, a binomial likelihood)."""
    choices = jnp.asarray(cfg.p_tw_choices, jnp.float32)
    with_tw = jnp.sum(known & has_tw).astype(jnp.float32)
    without = jnp.sum(known & ~has_tw).astype(jnp.float32)
    log_like = _xlogy(with_tw, choices) + _xlogy(without, 1.0 - choices)
    return choices[jax.random.categorical(key, log_like)]


def _xlogy(x: jax.Array, y: jax.Array) -> jax.Array:
    """x log y with 0 log 0 = 0 (a count of 0 at a probability of 0 rules nothing out)."""
    return jnp.where(x == 0, 0.0, x * jnp.log(jnp.maximum(y, 0.0)))
