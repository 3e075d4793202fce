"""Looking ahead at decision time: the rollout algorithm (Bertsekas) inside the compiled
simulator, `make_lookahead_policy`.

At each decision the policy

1. draws `scenarios` futures, S states from `jaxvrp.resample_unknown` (every leg not yet
   driven and every hidden customer redrawn, so nothing it does reads the true ones);
2. asks the base policy for its choice on the first of them and ranks the candidates:
   a learned base (its `info` holds `logits` and their `nodes`, as `ModelPolicy`
   records them) by its logits, its choice first; a rule (no logits) gives no ranking,
   so its choice comes first, then the other valid customers nearest first, the depot
   last. `candidates` of them are kept (`None`: every valid action). Over the
   earliest-due rule at N = 50, M = 5 (48 instances of seed 777, not the benchmark's;
   8 scenarios, paired against the rule) that order gave +12.3 with 2 candidates,
   where the depot as the second gave +0.6 and the rule's own second choice (asked
   again without its first) +4.7;
3. plays each candidate on each of the S states (the same S for every candidate, and
   the same keys: common random numbers, so candidates are compared on equal futures)
   and continues with the base policy to the end of the day, or for `depth` of its
   decisions and then adds the base's value of the state reached (`info["value"]`, a
   learned base's critic: the expected reward to go);
4. plays the candidate with the best mean return; ties go to the base's choice.

In expectation over the futures it is never worse than its base (the rollout
algorithm's cost improvement); with few scenarios the best of several noisy means
can mislead, more scenarios correct it. It is a central dispatcher: it simulates every
vehicle from the full known state (all revealed customers, every vehicle's position
and plan), whatever the view its base acts on, and picks among the acting vehicle's
valid actions (at a partial view, those of the vehicle's own view).

The base policy's carry is taken as a per-episode cache (`ModelPolicy`'s encoder
tables): it is passed to every continuation as it is, and with dynamic requests, whose
hidden customers differ between futures, rebuilt from each future's instance by the
base's `init_carry`. Continuations run in one `lax.while_loop` that stops when every
lane (instance x candidate x scenario) has finished; their trajectories are not kept.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from jaxvrp.env.dynamics import VRPTW
from jaxvrp.env.resample import resample_unknown
from jaxvrp.env.types import State, TimeStep


def lookahead_label(scenarios: int, candidates: int | None) -> str:
    """The decoding label of a lookahead in every output."""
    c = "all" if candidates is None else candidates
    return f"lookahead ({scenarios} scenarios, {c} candidates)"


@dataclasses.dataclass(frozen=True)
class LookaheadPolicy:
    """The rollout `Policy` of `make_lookahead_policy` (see the module docstring).

    `info` per decision: `candidates` [C] int32 (the candidate nodes, the base's choice
    first; 0 in unused slots) and `returns` [C] float32 (each one's mean return over
    the scenarios, the total reward at the end of the continuation; -inf in unused
    slots)."""

    env: VRPTW
    base: Any
    scenarios: int = 16
    candidates: int | None = 4
    depth: int | None = None

    def __post_init__(self):
        for name, optional in (("scenarios", False), ("candidates", True), ("depth", True)):
            value = getattr(self, name)
            if optional and value is None:
                continue
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                allowed = "an int >= 1" + (" or None" if optional else "")
                raise ValueError(f"{name} must be {allowed}; got {value!r}")
        if not callable(self.base):
            raise ValueError(f"base must be a rollout policy (a callable); got {self.base!r}")

    def init_carry(self, states: State) -> Any:
        """The base's per-episode carries of a batch of states [B] (None if it has none)."""
        return self.base.init_carry(states) if hasattr(self.base, "init_carry") else None

    def __call__(self, key: jax.Array, state: State, timestep: TimeStep, carry: Any):
        env, base, num = self.env, self.base, self.scenarios
        scenario_key, root_key, play_key = jax.random.split(key, 3)
        futures = jax.vmap(resample_unknown, in_axes=(None, None, 0))(
            env, state, jax.random.split(scenario_key, num)
        )  # [S]
        rebuild = env.config.dynamic_ratio > 0 and hasattr(base, "init_carry")
        carries = base.init_carry(futures) if rebuild else carry
        first = jax.tree.map(lambda x: x[0], futures)
        first_carry = jax.tree.map(lambda x: x[0], carries) if rebuild else carry
        node, info, base_carry = base(root_key, first, timestep, first_carry)
        next_carry = carry if rebuild else base_carry
        slots = timestep.observation.action_mask.shape[0]
        count = slots if self.candidates is None else min(self.candidates, slots)
        if count == 1:
            return node, {"candidates": node[None], "returns": jnp.zeros((1,))}, next_carry
        nodes, scores = _ranking(info, timestep, node)
        top, slots = jax.lax.top_k(scores, count)
        chosen = nodes[slots]
        valid = top > -jnp.inf

        play_keys = jax.random.split(play_key, num)  # one per scenario, shared by candidates
        per_future = jax.vmap(self._continue, in_axes=(0, 0 if rebuild else None, None, 0))
        per_candidate = jax.vmap(per_future, in_axes=(None, None, 0, None))
        returns = per_candidate(futures, carries, chosen, play_keys)  # [C, S]
        mean = jnp.where(valid, jnp.mean(returns, axis=1), -jnp.inf)
        best = jnp.argmax(mean)  # the first best: the base's choice on a tie
        info = {"candidates": jnp.where(valid, chosen, 0), "returns": mean}
        return chosen[best], info, next_carry

    def _continue(self, future: State, carry: Any, node: jax.Array, key: jax.Array):
        """[] the total reward after `node` on `future` and the base's continuation."""
        env, base = self.env, self.base
        instance = future.instance
        limit = env.max_steps if self.depth is None else self.depth
        state, _ = env.step(future, node)

        def decide(state, carry, key):
            # The timestep is rebuilt from the state: a base that does not read the
            # observation (an FO model) leaves its k-nearest selection out of the program.
            timestep = env._timestep(state, jnp.zeros(()), jnp.zeros((), bool))
            return base(key, state, timestep, carry)

        def cond(loop):
            dynamic, _, i = loop
            return ~dynamic.done & (i < limit)

        def body(loop):
            dynamic, carry, i = loop
            state = dynamic.replace(instance=instance)
            node, _, carry = decide(state, carry, jax.random.fold_in(key, i))
            state, _ = env.step(state, node)
            return state.replace(instance=None), carry, i + 1

        loop = (state.replace(instance=None), carry, jnp.zeros((), jnp.int32))
        dynamic, carry, _ = jax.lax.while_loop(cond, body, loop)
        total = dynamic.total_reward
        if self.depth is not None:
            state = dynamic.replace(instance=instance)
            _, info, _ = decide(state, carry, jax.random.fold_in(key, limit))
            if not isinstance(info, dict) or "value" not in info:
                raise ValueError(
                    "depth needs a base policy whose info holds 'value' (a learned policy's "
                    f"critic, as ModelPolicy records it); {type(base).__name__} gives none"
                )
            total = total + jnp.where(dynamic.done, 0.0, info["value"])
        return total


def make_lookahead_policy(
    env: VRPTW,
    base: Any,
    scenarios: int = 16,
    candidates: int | None = 4,
    depth: int | None = None,
) -> LookaheadPolicy:
    """A rollout policy that looks ahead over `base` (any rollout `Policy`, a rule or a
    learned one): up to `candidates` of the base's most likely actions (`None`: every
    valid one), each continued on the same `scenarios` futures from
    `jaxvrp.resample_unknown` with `base` to the end of the day (or for `depth` of its
    decisions, then the base's value), the best mean return played (ties: the base's
    choice). Its decisions never depend on the true unknowns. `scenarios`, `candidates`
    and `depth` below 1 raise `ValueError` naming the argument. Pass a greedy learned
    base (`make_greedy_policy`, logits recorded, its default): the continuations play
    the base as given. See `jaxvrp.eval.lookahead` for the details."""
    return LookaheadPolicy(env, base, scenarios, candidates, depth)


def _ranking(info: Any, timestep: TimeStep, node: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(nodes [A], scores [A]) of the action slots, higher first, -inf where invalid,
    +inf at the base's choice: a learned base's logits (from its info); for a rule,
    which gives no ranking, the other customers nearest first and the depot last (on
    48 instances at N = 50, M = 5, this order beat both the depot first
    and the rule's own second and third choices: `jaxvrp.eval.lookahead`)."""
    obs = timestep.observation
    if isinstance(info, dict) and "logits" in info and "nodes" in info:
        nodes, logits = info["nodes"], info["logits"]
        scores = jnp.where(logits > jnp.finfo(logits.dtype).min, logits, -jnp.inf)
    else:
        nodes = jnp.concatenate([jnp.zeros((1,), jnp.int32), obs.customer_nodes])
        size = nodes.shape[0]
        order = jnp.where(jnp.arange(size) == 0, -size, -jnp.arange(size))
        scores = jnp.where(obs.action_mask, order.astype(jnp.float32), -jnp.inf)
    own = jnp.argmax(nodes == node)  # the base's slot (the depot: slot 0)
    return nodes, jnp.where(jnp.arange(nodes.shape[0]) == own, jnp.inf, scores)
