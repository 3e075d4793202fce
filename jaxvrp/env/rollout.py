"""One `lax.scan` rollout for every use: heuristics, training stages, evaluation."""

from __future__ import annotations

import functools
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp

from jaxvrp.env.constants import EXPIRED, LATE, SERVED
from jaxvrp.env.dynamics import VRPTW
from jaxvrp.env.types import Observation, State, TimeStep


class Policy(Protocol):
    """`policy(key, state, timestep, carry) -> (node, info, carry)` for ONE instance.

    `key` is a fresh PRNG key for this decision; `state` is the full environment state
    (a partially observable policy must read only `timestep.observation`, a fully
    observable one may call `env.observe_full(state)`); `node` is an int32 scalar
    (0 = depot, 1..N = customer); `info` is any pytree recorded per decision (log-prob,
    logits, ...); `carry` is threaded through the episode (per-episode caches, recurrent
    state; `None` if unused).
    """

    def __call__(
        self, key: jax.Array, state: State, timestep: TimeStep, carry: Any
    ) -> tuple[jax.Array, Any, Any]: ...


class Trajectory(NamedTuple):
    """Per-decision record of a rollout, [T] (or [B, T] from `rollout`).

    Steps after an episode's end (`valid` False) hold `action` 0, `reward` 0, `done`
    True, `invalid_action` False and zeros in every `info` leaf, whether the rest of the
    batch still runs or not; `vehicle`, `time` and the observations keep their last
    values. Losses must select the live decisions with `valid` alone (a zero log-prob
    or value is not a marker of the end).
    """

    action: jax.Array  # [T] int32: node the policy chose (before invalid -> depot); 0 after the end
    reward: jax.Array  # [T] float32: timestep reward (0 after the end)
    done: jax.Array  # [T] bool: the episode has ended after this step
    valid: jax.Array  # [T] bool: a live decision (the episode had not ended before it)
    vehicle: jax.Array  # [T] int32: the acting vehicle
    time: jax.Array  # [T] float32, minutes: the clock at the decision
    invalid_action: jax.Array  # [T] bool: the action was outside the mask
    info: Any  # [T, ...] pytree returned by the policy; zeros after the end
    observation: Observation | None  # [T, ...] the acting vehicle's view, if recorded
    full_observation: Observation | None  # [T, ...] the FO view, if recorded
    # [T, ...] the state at the decision with its instance and its record of driven legs
    # (`visited_by`, `returned`) left out (None), if recorded: the FO view of every
    # decision at O(N + M) per step instead of observe_full's O(N) slots of features
    # (rebuilt from it by `VRPTW.observe_nodes`)
    state: State | None


def rollout(
    env: VRPTW,
    policy: Policy,
    key: jax.Array,
    state: State,
    timestep: TimeStep,
    carry: Any = None,
    *,
    num_steps: int | None = None,
    record_observations: bool = False,
    record_full_observations: bool = False,
    record_states: bool = False,
) -> tuple[State, TimeStep, Trajectory]:
    """Runs a batch of episodes for `num_steps` decisions (default `env.max_steps`).

    `state`, `timestep` and `carry` carry a leading batch axis B; `policy` and
    `env.step` are single-instance functions, vmapped here. One fixed-length
    `lax.scan`: steps after an episode's end are no-ops marked `valid = False` that
    record zeros (the policy's `info` and action included, see `Trajectory`), and once
    every episode of the batch has ended the remaining iterations skip the work (a
    batch-level `lax.cond`, so the result is the same, only cheaper). Consumes `key`:
    one key, split into one per episode, or those [B] keys themselves (a batch run in
    parts then gets the keys of the whole).
    Returns the final state and timestep [B] and the trajectory [B, T]. Jit it at the
    call site. `record_observations`, `record_full_observations`, `record_states`: the
    trajectory keeps the acting vehicle's view, the FO view (`observe_full`), or the
    state itself (without its instance) at every decision.
    """
    num_steps = env.max_steps if num_steps is None else num_steps
    batch = state.time.shape[0]
    instance_keys = key if _is_key_batch(key) else jax.random.split(key, batch)

    def decide(key, state, timestep, carry):
        # Named scopes: the compiled program's op names say which part a kernel is of
        # (benchmarks/decision_path.py --profile).
        with jax.named_scope("policy"):
            node, info, carry = policy(key, state, timestep, carry)
        with jax.named_scope("env_step"):
            next_state, next_timestep = env.step(state, node)
        live = ~state.done
        # After its end an episode records zeros, as in the batch-level idle step below:
        # the policy's outputs there are for a state nobody acts in.
        node, info = jax.tree.map(
            lambda x: jnp.where(live, x, jnp.zeros_like(x)), (jnp.asarray(node, jnp.int32), info)
        )
        record = Trajectory(
            action=node,
            reward=next_timestep.reward,
            done=next_timestep.done,
            valid=live,
            vehicle=state.vehicle,
            time=state.time,
            invalid_action=next_timestep.extras["invalid_action"],
            info=info,
            observation=timestep.observation if record_observations else None,
            full_observation=env.observe_full(state) if record_full_observations else None,
            state=_recorded(state) if record_states else None,
        )
        return (next_state, next_timestep, carry), record

    batched_decide = jax.vmap(decide)

    def live_step(loop, t):
        state, timestep, carry = loop
        keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(instance_keys, t)
        return batched_decide(keys, state, timestep, carry)

    def idle_step(loop, t):
        # Same shapes as a live step; every episode has ended, so nothing changes.
        _, record = jax.eval_shape(live_step, loop, t)
        state, timestep, _ = loop
        zeros = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), record)
        zeros = zeros._replace(
            done=jnp.ones_like(zeros.done),
            vehicle=state.vehicle,
            time=state.time,
            observation=timestep.observation if record_observations else None,
            full_observation=(
                jax.vmap(env.observe_full)(state) if record_full_observations else None
            ),
            state=_recorded(state) if record_states else None,
        )
        timestep = timestep.replace(
            reward=jnp.zeros_like(timestep.reward),
            extras=jax.tree.map(jnp.zeros_like, timestep.extras),
        )
        return (state, timestep, loop[2]), zeros

    def body(loop, t):
        return jax.lax.cond(jnp.all(loop[0].done), idle_step, live_step, loop, t)

    (state, timestep, _), trajectory = jax.lax.scan(
        body, (state, timestep, carry), jnp.arange(num_steps)
    )
    # scan stacks time first: [T, B, ...] -> [B, T, ...]
    trajectory = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), trajectory)
    return state, timestep, trajectory


def _is_key_batch(key: jax.Array) -> bool:
    """`key` is [B] keys (typed) or [B, 2] (raw uint32), not one key."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return key.ndim == 1
    return key.ndim == 2


def _recorded(state: State) -> State:
    """What a trajectory keeps of a state: all but the instance and the driven legs."""
    return state.replace(instance=None, visited_by=None, returned=None)


def episode_outcomes(final: State, trajectory: Trajectory) -> dict[str, jax.Array]:
    """Per-episode outcomes [B] of a rollout (its final state and trajectory): total
    reward, served / late / expired customers, live decisions and invalid actions (int32
    counts)."""
    status = final.status
    return {
        "reward": final.total_reward,
        "served": jnp.sum(status == SERVED, axis=-1),
        "late": jnp.sum(status == LATE, axis=-1),
        "expired": jnp.sum(status == EXPIRED, axis=-1),
        "decisions": jnp.sum(trajectory.valid, axis=-1),
        "invalid": jnp.sum(trajectory.invalid_action & trajectory.valid, axis=-1),
    }


def batch_reset(env: VRPTW, key: jax.Array, batch_size: int, k1, k2) -> tuple[State, TimeStep]:
    """`batch_size` fresh episodes: `env.reset` vmapped (and jitted, so that a call
    outside `jit` compiles one program instead of dispatching every operation of the
    generator and the observation one by one). k1, k2 are scalars or [B] arrays
    (per-instance k), checked when concrete. Consumes `key`."""
    env.check_k(k1, k2)
    keys = jax.random.split(key, batch_size)
    k1 = jnp.broadcast_to(jnp.asarray(k1, jnp.int32), (batch_size,))
    k2 = jnp.broadcast_to(jnp.asarray(k2, jnp.int32), (batch_size,))
    return _reset_many(env, keys, k1, k2)


@functools.partial(jax.jit, static_argnums=0)
def _reset_many(env: VRPTW, keys: jax.Array, k1: jax.Array, k2: jax.Array):
    return jax.vmap(env.reset)(keys, k1, k2)
