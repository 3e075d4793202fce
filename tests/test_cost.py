"""The compute cost of a program (`jaxvrp.policy.cost`): FLOPs, bytes moved, kernels and
loops as XLA counts them, and the roofline time they set."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from jaxvrp import VRPTW, EnvConfig, ModelConfig, PolicyModel
from jaxvrp.policy.cost import ProgramCost, entry_kernels, policy_flops, program_cost, xla_flops

# One xdist worker runs this module (pyproject: --dist loadgroup): its module fixtures and
# cached programs are built once, not once per worker.
pytestmark = pytest.mark.xdist_group("cost")


def test_flops_are_counted_and_fast_is_cheaper_per_decision():
    a, b = jnp.ones((8, 16)), jnp.ones((16, 4))
    assert xla_flops(lambda x, y: x @ y, a, b) == pytest.approx(2 * 8 * 16 * 4, rel=0.01)
    env_cfg = EnvConfig(num_customers=10, num_vehicles=3)
    fast = PolicyModel.create(ModelConfig.small(variant="fast"), env_cfg)
    out = policy_flops(fast, jax.jit(fast.init)(jax.random.key(35)))
    assert set(out) == {"apply_po", "apply_fo", "decision_po", "decision_fo", "episode_cache"}
    assert all(v > 0 for v in out.values())
    # The transformer has nothing to cache: a decision costs a whole `apply`.
    tf = PolicyModel.create(ModelConfig.small(variant="transformer"), env_cfg)
    env = VRPTW(env_cfg)
    state, _ = jax.jit(env.reset, static_argnums=(1, 2))(jax.random.key(36), 2, 10)
    tf_params = jax.jit(tf.init)(jax.random.key(35))
    assert tf.init_cache(tf_params, state.instance) is None
    tf_fo = xla_flops(tf.apply, tf_params, jax.jit(env.observe_full)(state))
    assert out["decision_fo"] < tf_fo / 3


def test_program_cost_counts_bytes_kernels_and_loops():
    a, b = jnp.ones((8, 16)), jnp.ones((16, 4))
    cost = program_cost(lambda x, y: x @ y, a, b)
    # one matrix product: its two operands and its output, float32
    assert cost.bytes == pytest.approx(4 * (8 * 16 + 16 * 4 + 8 * 4), rel=0.01)
    assert (cost.kernels, cost.loops) == (1, 0)
    looped = program_cost(lambda x: jax.lax.fori_loop(0, 3, lambda i, y: jnp.tanh(y) * 2, x), a)
    assert looped.loops == 1 and looped.kernels >= 1
    text = """HloModule m\n\nENTRY %main (p: f32[2]) -> f32[2] {\n  %p = f32[2]{0} parameter(0)
  %c = f32[] constant(1)\n  %f = f32[2]{0} fusion(%p, %c), kind=kLoop, calls=%g
  %t = (f32[2]{0}, s32[]) tuple(%f, %c)\n  %w = (f32[2]{0}, s32[]) while(%t), body=%b
  ROOT %d = f32[2]{0} get-tuple-element(%w), index=0\n}\n"""
    assert entry_kernels(text) == (2, 1)  # the fusion and the loop
    ideal = ProgramCost(flops=2e9, bytes=1e9, kernels=1, loops=0)
    assert ideal.roofline_s(1e12, 1e12) == pytest.approx(2e-3)  # arithmetic-bound
    assert ideal.roofline_s(1e13, 1e11) == pytest.approx(1e-2)  # memory-bound
    assert ideal.scaled(3).flops == 6e9 and ideal.scaled(3).kernels == 1
