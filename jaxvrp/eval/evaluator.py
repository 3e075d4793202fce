"""One method's episodes on a set of instances, as one compiled program: `make_evaluator`
and the rollout policies it runs (a learned policy, alone or watched by the expert).

Parameters and the per-instance views k1, k2 are arguments, so every view and every run
of one model share a program. Decoding is greedy by default; with `samples` S > 1 each
instance keeps the best of S sampled episodes, a choice made with hindsight of the
realised speeds (they are instance data), which every output labels (`decoding_label`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from jaxvrp.env.dynamics import VRPTW
from jaxvrp.env.rollout import episode_outcomes, rollout
from jaxvrp.eval.tv import CompareWithExpert
from jaxvrp.policy.model import ModelPolicy, PolicyModel


def decoding_label(kind: str, samples: int) -> str:
    """How a method chose its actions, as every output labels it: "greedy" (learned
    policies and the expert at S = 1), "best of S (hindsight)" (S > 1: the best of S
    sampled episodes on the same realised speeds, chosen after seeing them), "rule" (the
    heuristics), "online re-planning" (the rolling-horizon baseline) or "clairvoyant"
    (the hindsight reference)."""
    if kind in ("policy", "expert"):
        return "greedy" if samples == 1 else f"best of {samples} (hindsight)"
    return {"baseline": "rule", "rolling": "online re-planning"}.get(kind, "clairvoyant")


def make_evaluator(
    env: VRPTW, build: Callable[[Any], Any], samples: int = 1, chunk: int | None = None
) -> Callable:
    """`run(params, key, instances [I], k1 [I], k2 [I]) -> {name: [I]}` (unjitted): the
    episodes on `instances`, with per-instance views, of the rollout policy
    `build(params)` (an object with `__call__` and, if it has a per-episode cache,
    `init_carry`). Parameters are an argument, so runs of one model share a compiled
    program. Keys: those of `episode_outcomes` (reward, served, late, expired,
    decisions, invalid), and tv_sum, tv_max where the policy records `tv`. With
    `samples` S > 1 the best of S episodes per instance (the policy must sample),
    decisions and TV over all S. With `chunk` the instances run `chunk` at a time
    (`lax.map`; the last chunk filled with copies of the last instance, whose results
    are dropped): the same results in less memory."""
    if not (isinstance(samples, int) and samples >= 1):
        raise ValueError(f"samples must be an int >= 1; got {samples!r}")
    if chunk is not None and not (isinstance(chunk, int) and chunk >= 1):
        raise ValueError(f"chunk must be an int >= 1 or None; got {chunk!r}")
    if chunk is not None and samples > 1:
        raise ValueError("chunk runs greedy episodes (samples = 1)")

    def once(params, key, instances, k1, k2):
        policy = build(params)
        states, timesteps = jax.vmap(env.init)(instances, k1, k2)
        carry = policy.init_carry(states) if hasattr(policy, "init_carry") else None
        final, _, traj = rollout(env, policy, key, states, timesteps, carry)
        out = episode_outcomes(final, traj)
        if isinstance(traj.info, dict) and "tv" in traj.info:
            tv = jnp.where(traj.valid, traj.info["tv"], 0.0)
            out["tv_sum"], out["tv_max"] = tv.sum(-1), tv.max(-1)
        return out

    def run(params, key, instances, k1, k2):
        num = k1.shape[0]
        if chunk is None or chunk >= num:
            return best_of(params, key, instances, k1, k2)
        # Each instance's key is its own (the rollout splits one key by instance), so
        # chunks get the slices of the keys the whole batch would have used.
        keys = jax.random.split(key, num)  # rollout takes them as they are
        parts = -(-num // chunk)
        fill = lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], parts * chunk - num, 0)])  # noqa: E731
        split = lambda x: fill(x).reshape(parts, chunk, *x.shape[1:])  # noqa: E731
        args = jax.tree.map(split, (keys, instances, k1, k2))
        outs = jax.lax.map(lambda a: once(params, *a), args)
        return jax.tree.map(lambda x: x.reshape(parts * chunk, *x.shape[2:])[:num], outs)

    def best_of(params, key, instances, k1, k2):
        if samples == 1:
            return once(params, key, instances, k1, k2)
        outs = jax.lax.map(
            lambda k: once(params, k, instances, k1, k2), jax.random.split(key, samples)
        )  # [S, I]
        best = jnp.argmax(outs["reward"], axis=0)  # the first best sample
        res = {
            name: jnp.take_along_axis(outs[name], best[None], axis=0)[0]
            for name in ("reward", "served", "late", "expired")
        }
        res["decisions"] = outs["decisions"].sum(0)
        if "tv_sum" in outs:
            res["tv_sum"], res["tv_max"] = outs["tv_sum"].sum(0), outs["tv_max"].max(0)
        return res

    return run


def model_policy_builder(model: PolicyModel, view: str, greedy: bool) -> Callable:
    """`build(params)` of a `ModelPolicy` (no logits recorded) for `make_evaluator`."""
    return lambda params: ModelPolicy(model, params, view=view, greedy=greedy, record_logits=False)


def compared_policy_builder(model: PolicyModel, expert: PolicyModel, greedy: bool) -> Callable:
    """`build((params, expert_params))` of a PO `ModelPolicy` watched by the expert
    (`CompareWithExpert`) for `make_evaluator`."""

    def build(both):
        params, expert_params = both
        return CompareWithExpert(ModelPolicy(model, params, greedy=greedy), expert, expert_params)

    return build
