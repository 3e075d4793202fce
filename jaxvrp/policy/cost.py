"""Compute cost of the policy: FLOPs, bytes and kernels from XLA's compiled program.

XLA counts the floating-point operations of the compiled program (matrix products as
2 m n k, elementwise ops as one per element), so the figures include softmax, LayerNorm
and feature scaling, not only the matrix products; its bytes are those every top-level
operation reads and writes (a fused kernel's inputs and outputs, not its internals). The
body of a loop or a `cond` is counted once, not per iteration: use these functions on
loop-free programs (one decision, one cache, one training chunk at trip count 1), as
`policy_flops` and `benchmarks/roofline.py` do.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any

import jax

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.dynamics import VRPTW

# Top-level operations of a compiled program that launch no kernel of their own.
_NOT_KERNELS = frozenset({"parameter", "constant", "get-tuple-element", "tuple", "bitcast"})


@dataclasses.dataclass(frozen=True)
class ProgramCost:
    """The cost of one call of a compiled program."""

    flops: float  # floating-point operations (XLA's count)
    bytes: float  # bytes its top-level operations read and write (XLA's "bytes accessed")
    kernels: int  # top-level operations of the entry computation that launch a kernel
    loops: int  # while loops among them (their bodies are counted once)

    def roofline_s(self, peak_flops: float, bandwidth: float) -> float:
        """The ideal seconds of one call on a device of `peak_flops` FLOP/s and
        `bandwidth` bytes/s: the larger of the arithmetic and the memory time."""
        return max(self.flops / peak_flops, self.bytes / bandwidth)

    def scaled(self, factor: float) -> ProgramCost:
        """`factor` calls' worth of FLOPs and bytes (the kernels of one call)."""
        return dataclasses.replace(self, flops=self.flops * factor, bytes=self.bytes * factor)


def entry_kernels(hlo_text: str) -> tuple[int, int]:
    """(kernels, while loops) of a compiled program's text: the operations of its ENTRY
    computation other than parameters, constants, tuples and bitcasts; each is one
    kernel (a fusion, a library call such as a matrix product, a copy) or a loop."""
    match = re.search(r"^ENTRY [^\n]*\{\n(.*?)^\}", hlo_text, re.M | re.S)
    if match is None:
        raise ValueError("no ENTRY computation in the program text")
    ops = re.findall(r"^\s*(?:ROOT )?%?[\w.\-]+ = .*?\s([a-z][\w\-]*)\(", match.group(1), re.M)
    kernels = [op for op in ops if op not in _NOT_KERNELS]
    return len(kernels), kernels.count("while")


def program_cost(fn, *args) -> ProgramCost:
    """The `ProgramCost` of one call of `jit(fn)(*args)`, from the compiled program."""
    return compiled_cost(jax.jit(fn).lower(*args).compile())


def compiled_cost(compiled) -> ProgramCost:
    """The `ProgramCost` of one call of an already compiled program (`jit(f).lower(...)
    .compile()`)."""
    analysis = compiled.cost_analysis()
    if isinstance(analysis, (list, tuple)):  # older jax: one dict per device program
        analysis = analysis[0]
    kernels, loops = entry_kernels(compiled.as_text())
    return ProgramCost(
        flops=float(analysis.get("flops", 0.0)),
        bytes=float(analysis.get("bytes accessed", 0.0)),
        kernels=kernels,
        loops=loops,
    )


def xla_flops(fn, *args) -> float:
    """FLOPs of one call of `fn(*args)`, from the compiled program's cost analysis."""
    return program_cost(fn, *args).flops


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
