"""A Jumanji environment around `VRPTW`, so that Jumanji's wrappers (auto-reset, vmap) and
the training loops written for Jumanji drive jaxvrp. Needs the optional extra:
`pip install "jaxvrp[jumanji]"`.

Decisions (where Jumanji's conventions and jaxvrp's differ):

- the action is a slot of the observation's `action_mask` (0 = the depot, i = the i-th
  observed customer), as Jumanji's discrete environments take indices into their
  masks; the adapter maps it to the node (`slot_to_node`) for `VRPTW.step`. A slot
  outside the mask is executed as the depot and flagged, as in jaxvrp
  (`extras["invalid_action"]`);
- the state wraps jaxvrp's `State` with the PRNG key Jumanji's auto-reset reads
  (`JumanjiState.key`) and the current observation (so a step observes once);
  `reset(key)` draws a fresh instance (`VRPTW.reset`) with the adapter's (k1, k2);
- the observation is jaxvrp's `Observation` (its spec lists every field); the reward is
  the step's (float32), the discount 1 until the episode's last step and 0 there;
  `extras["invalid_action"]` rides along.
"""

from __future__ import annotations

from functools import cached_property

import jax
import jax.numpy as jnp
from flax import struct

try:
    import jumanji
    from jumanji import specs
    from jumanji.types import restart, termination, transition
except ImportError as e:  # pragma: no cover - exercised without the extra
    raise ImportError('jaxvrp.jumanji_env needs Jumanji: pip install "jaxvrp[jumanji]"') from e

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.dynamics import VRPTW
from jaxvrp.env.heuristics import slot_to_node
from jaxvrp.env.types import Observation, State


@struct.dataclass
class JumanjiState:
    """jaxvrp's state and the key Jumanji's auto-reset splits for the next episode.

    Attributes:
        env_state: jaxvrp's `State` of the episode.
        key: a PRNG key (`jax.random.key`), split by `reset` and kept by `step`, for
            Jumanji's auto-reset wrapper to draw the next episode from.
        observation: the acting vehicle's current view, kept so that `step` can map an
            action slot to its node without observing again.
    """

    env_state: State
    key: jax.Array  # a PRNG key (`jax.random.key`)
    observation: Observation  # the acting vehicle's current view (maps slots to nodes)


class JumanjiVRPTW(jumanji.Environment):
    """`VRPTW(config)` as a `jumanji.Environment` observed with (k1, k2) (default: the
    config's buffers K1, K2).

    Example:
        ```python
        import jax
        from jaxvrp import EnvConfig
        from jaxvrp.jumanji_env import JumanjiVRPTW

        env = JumanjiVRPTW(EnvConfig(num_customers=20, num_vehicles=4), k1=3, k2=10)
        state, timestep = jax.jit(env.reset)(jax.random.key(0))
        state, timestep = jax.jit(env.step)(state, 0)  # slot 0: the depot
        ```
    """

    def __init__(self, config: EnvConfig, k1: int | None = None, k2: int | None = None):
        """The environment of `config`, every episode observed with (k1, k2).

        Args:
            config: the instance distribution and the static buffers (`EnvConfig`).
            k1: other vehicles observed, 0 <= k1 <= K1 (default K1, `config.max_k1` or
                M-1).
            k2: customers observed, 1 <= k2 <= K2 (default K2, `config.max_k2` or N).

        Raises:
            ValueError: k1 or k2 outside its range.
        """
        self.config = config
        self.env = VRPTW(config)
        self.k1 = config.K1 if k1 is None else k1
        self.k2 = config.K2 if k2 is None else k2
        self.env.check_k(self.k1, self.k2)  # ValueError names a k out of range
        super().__init__()

    def __repr__(self) -> str:
        c = self.config
        return f"JumanjiVRPTW(N={c.num_customers}, M={c.num_vehicles}, k1={self.k1}, k2={self.k2})"

    def reset(self, key: jax.Array):
        """Starts an episode on a freshly generated instance (`VRPTW.reset`).

        Returns the pair (state, timestep): the `JumanjiState` and Jumanji's first
        `TimeStep` (`restart`: reward 0, discount 1), whose observation is the first
        acting vehicle's view and whose `extras["invalid_action"]` is False.

        Args:
            key: a PRNG key; split into the instance's key and the one the state keeps.
        """
        key, sub = jax.random.split(key)
        state, ts = self.env.reset(sub, self.k1, self.k2)
        return JumanjiState(state, key, ts.observation), restart(
            ts.observation, extras=dict(ts.extras)
        )

    def step(self, state: JumanjiState, action: jax.Array):
        """Executes one decision of the acting vehicle (`VRPTW.step`).

        Returns the pair (state, timestep): the next `JumanjiState` (its key unchanged)
        and Jumanji's `TimeStep`, with the step's reward (float32), a `transition`
        (discount 1) while the episode goes on or a `termination` (discount 0) on its
        last step, the next acting vehicle's observation and `extras["invalid_action"]`.

        Args:
            state: the current `JumanjiState`.
            action: an int32 scalar, a slot of the observation's `action_mask`: 0 = the
                depot, i = the i-th observed customer. A slot outside the mask is
                executed as the depot, with no penalty, and flagged in
                `extras["invalid_action"]`.
        """
        node = slot_to_node(state.observation, jnp.asarray(action, jnp.int32))
        env_state, ts = self.env.step(state.env_state, node)
        reward = jnp.asarray(ts.reward, jnp.float32)
        extras = dict(ts.extras)
        timestep = jax.lax.cond(
            ts.done,
            lambda: termination(reward, ts.observation, extras=extras),
            lambda: transition(reward, ts.observation, extras=extras),
        )
        return JumanjiState(env_state, state.key, ts.observation), timestep

    @cached_property
    def observation_spec(self) -> specs.Spec[Observation]:
        """The spec of jaxvrp's `Observation`, one entry per field, with the config's
        buffer sizes K1, K2 (a smaller k leaves slots empty): features float32,
        `customer_nodes` in 0..N and `vehicle_ids`, `vehicle` in 0..M-1 (int32), the
        masks bool."""
        k1, k2 = self.config.K1, self.config.K2
        f32, i32 = jnp.float32, jnp.int32
        n, m = self.config.num_customers, self.config.num_vehicles
        return specs.Spec(
            Observation,
            "ObservationSpec",
            self_features=specs.Array((3,), f32, "self_features"),
            depot_features=specs.Array((3,), f32, "depot_features"),
            customer_features=specs.Array((k2, 8), f32, "customer_features"),
            customer_nodes=specs.BoundedArray((k2,), i32, 0, n, "customer_nodes"),
            customer_mask=specs.Array((k2,), bool, "customer_mask"),
            action_mask=specs.Array((1 + k2,), bool, "action_mask"),
            vehicle_features=specs.Array((k1, 5), f32, "vehicle_features"),
            vehicle_ids=specs.BoundedArray((k1,), i32, 0, m - 1, "vehicle_ids"),
            vehicle_mask=specs.Array((k1,), bool, "vehicle_mask"),
            vehicle=specs.BoundedArray((), i32, 0, m - 1, "vehicle"),
        )

    @cached_property
    def action_spec(self) -> specs.DiscreteArray:
        """A discrete action over the 1 + K2 slots of the action mask (int32): slot 0 the
        depot, slot i the i-th observed customer."""
        return specs.DiscreteArray(1 + self.config.K2, jnp.int32, "action")

    @cached_property
    def reward_spec(self) -> specs.Array:
        """A float32 scalar: +price per customer served on time, -penalty per late visit
        or expired customer, as credited during the step."""
        return specs.Array((), jnp.float32, "reward")
