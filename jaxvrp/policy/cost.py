"""Compute cost of the policy: FLOPs per decision from XLA's cost analysis.

XLA counts the floating-point operations of the compiled program (matrix products as
2 m n k, elementwise ops as one per element), so the figures include softmax, LayerNorm
and feature scaling, not only the matrix products. The body of a loop or a `cond` is
counted once, not per iteration: use these functions on loop-free programs (one
decision, one cache), as `policy_flops` does.
"""

from __future__ import annotations

from typing import Any

import jax

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.dynamics import VRPTW


def xla_flops(fn, *args) -> float:
    """FLOPs of one call of `fn(*args)`, from the compiled program's cost analysis."""
    analysis = jax.jit(fn).lower(*args).compile().cost_analysis()
    if isinstance(analysis, (list, tuple)):  # older jax: one dict per device program
        analysis = analysis[0]
    return float(analysis["flops"])


def policy_flops(model, params: Any, env_config: EnvConfig | None = None) -> dict[str, float]:
    """FLOPs of one decision of `model` (a `jaxvrp.policy.PolicyModel`) on a state of
    `env_config` (default: the model's), for the PO view (K1 x K2 buffers) and the FO
    view (M-1 x N):

    - `apply_po`, `apply_fo`: `apply` from the observation alone;
    - `decision_po`, `decision_fo`: `apply_cached`, the per-decision cost in a rollout;
    - `episode_cache`: `init_cache`, paid once per episode (0 for `transformer`).
    """
    cfg = env_config if env_config is not None else model.env_config
    env = VRPTW(cfg)
    state, timestep = env.reset(jax.random.key(0), cfg.K1, cfg.K2)
    po, fo = timestep.observation, env.observe_full(state)
    cache = model.init_cache(params, state.instance)
    out = {
        "apply_po": xla_flops(model.apply, params, po),
        "apply_fo": xla_flops(model.apply, params, fo),
        "decision_po": xla_flops(model.apply_cached, params, cache, po),
        "decision_fo": xla_flops(model.apply_cached, params, cache, fo),
    }
    out["episode_cache"] = (
        0.0 if cache is None else xla_flops(model.init_cache, params, state.instance)
    )
    return out
