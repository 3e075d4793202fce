"""The `fast` trunk's token parts against the dense arrays they stand for: the node-order
dynamic features as `NodeDynamic` (an episode's part, a decision's constant, two numbers
per customer and decision), the depot and vehicle tokens as `OtherTokens`, the softmax
as numerators over a denominator, and the default group size of the training pass."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvrp import VRPTW, EnvConfig, ModelConfig, PolicyModel, pad_instance
from jaxvrp.policy import features as feats
from jaxvrp.policy.fast import LinearTokens, OtherTokens, other_inputs, two_part_exp
from jaxvrp.policy.features import NUM_DYNAMIC, Scales

N, M = 12, 3


@pytest.fixture(scope="module")
def node_view():
    """A state at t > 0 of an instance padded from 10 to 12 customers, its FO view in
    node order, the instance and the scales."""
    cfg = EnvConfig(num_customers=N, num_vehicles=M)
    small = VRPTW(EnvConfig(num_customers=10, num_vehicles=M)).generate(jax.random.key(3))
    instance = pad_instance(small, N, M)
    env = VRPTW(cfg)
    state, _ = env.init(instance, M - 1, N)
    state = state.replace(time=jnp.float32(37.5), vehicle_node=state.vehicle_node.at[0].set(4))
    return env.observe_nodes(state), instance, Scales.of(cfg)


def _parts(obs, instance, s):
    present = jnp.arange(N) < instance.num_customers
    fixed = feats.node_fixed(instance.customer_xy, instance.ready, instance.due, present, s)
    ego = feats.node_ego(obs, s)[None]
    varying = feats.node_varying(instance.customer_xy, instance.ready, obs, s)[None]
    return feats.NodeDynamic(fixed, ego, varying, feats.dynamic_maps(s))


def _dense(x: feats.NodeDynamic) -> jax.Array:
    """[T, 7, N]: the features the parts stand for, composed as `NodeDynamic` says."""
    p_f, p_e, p_v = x.maps
    fixed = jnp.einsum("fp,pn->fn", p_f, x.fixed[:4])[None]
    return (
        fixed
        + jnp.einsum("fe,te->tf", p_e, x.ego)[..., None]
        + jnp.einsum("fv,tvn->tfn", p_v, x.varying)
    )


def test_node_parts_rebuild_the_observations_dynamic_features(node_view):
    obs, instance, s = node_view
    x = _parts(obs, instance, s)
    # The reference: the slots' own features (node order: slot j-1 is node j while
    # PENDING), through the same scaling the PO pass uses.
    reference = feats.dynamic_from_observation(obs, s)  # [7, N]
    pending = np.asarray(obs.customer_mask)
    assert pending.sum() == 10  # the padding customers are never pending
    np.testing.assert_allclose(
        np.asarray(_dense(x)[0])[:, pending], np.asarray(reference)[:, pending], atol=2e-6
    )
    # The row of ones marks the instance's own customers; padding columns are zeros.
    np.testing.assert_array_equal(np.asarray(x.fixed[4]), [1.0] * 10 + [0.0] * 2)
    np.testing.assert_array_equal(np.asarray(x.fixed[:, 10:]), 0.0)


@pytest.mark.parametrize("matmul", [False, True])
def test_linear_tokens_read_node_parts_as_the_dense_features(node_view, matmul):
    obs, instance, s = node_view
    one = _parts(obs, instance, s)
    # T = 3 decisions of one episode: the same fixed part, their own ego and varying.
    shift = jnp.array([0.0, 0.3, -0.7])[:, None]
    x = one._replace(
        ego=one.ego + shift, varying=jnp.concatenate([one.varying] * 3) + shift[..., None]
    )
    dense = _dense(x)
    tokens = LinearTokens(NUM_DYNAMIC, 16, 4, matmul=matmul)
    q = jax.random.normal(jax.random.key(1), (3, 16))
    w = jax.nn.softmax(jax.random.normal(jax.random.key(2), (3, 4, N)), -1)
    w = w * (jnp.arange(N) < 10)  # weights 0 on the padding customers, as a softmax gives
    params = tokens.init(jax.random.key(0), dense, q, method=LinearTokens.scores)
    got = tokens.apply(params, x, q, method=LinearTokens.scores)
    want = tokens.apply(params, dense, q, method=LinearTokens.scores)
    # The instance's own customers; a padding customer's score (never unmasked: it is
    # never pending) lacks the decision's constant, its column of `fixed` being zeros.
    np.testing.assert_allclose(np.asarray(got)[..., :10], np.asarray(want)[..., :10], atol=1e-5)
    got = tokens.apply(params, x, w, method=LinearTokens.read)
    want = tokens.apply(params, dense, w, method=LinearTokens.read)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)


def _dense_other(depot, veh, mask):
    """[T, 10, 1+K1] the old way: every token a column of all 10 rows, mostly zeros."""
    t, k1 = veh.shape[:2]
    col = np.zeros((t, 10, 1 + k1), np.float32)
    col[:, 0:3, 0], col[:, 8, 0] = depot, 1.0
    col[:, 3:8, 1:] = np.swapaxes(np.where(mask[..., None], veh, 0.0), 1, 2)
    col[:, 9, 1:] = mask
    return jnp.asarray(col)


@pytest.mark.parametrize("k1", [0, 4])
@pytest.mark.parametrize("matmul", [False, True])
def test_other_tokens_read_as_the_dense_depot_and_vehicle_columns(k1, matmul):
    rng = np.random.default_rng(0)
    depot = rng.normal(size=(2, 3)).astype(np.float32)
    veh = rng.normal(size=(2, k1, 5)).astype(np.float32)
    mask = rng.random((2, k1)) < 0.6
    veh_garbage = np.where(mask[..., None], veh, 1e6)  # empty slots' contents never read
    x = other_inputs(jnp.asarray(depot), jnp.asarray(veh_garbage), jnp.asarray(mask))
    dense = _dense_other(depot, veh, mask)
    tokens = LinearTokens(10, 16, 4, matmul=matmul)
    q = jax.random.normal(jax.random.key(1), (2, 16))
    w = jax.nn.softmax(jax.random.normal(jax.random.key(2), (2, 4, 1 + k1)), -1)
    params = tokens.init(jax.random.key(0), dense, q, method=LinearTokens.scores)
    for method, args in ((LinearTokens.scores, q), (LinearTokens.read, w)):
        got = tokens.apply(params, x, args, method=method)
        want = tokens.apply(params, dense, args, method=method)
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
    assert isinstance(x, OtherTokens)


def test_two_part_exp_over_its_total_is_the_masked_softmax():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(3, 5)).astype(np.float32), rng.normal(size=(3, 2)).astype(np.float32)
    a_mask, b_mask = rng.random((3, 5)) < 0.5, np.array([[True, False]] * 3)
    ea, eb, total = two_part_exp(a, a_mask, b, b_mask)
    joint = np.where(np.concatenate([a_mask, b_mask], 1), np.concatenate([a, b], 1), -np.inf)
    want = np.asarray(jax.nn.softmax(jnp.asarray(joint), -1))
    got = np.concatenate([np.asarray(ea / total), np.asarray(eb / total)], 1)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)


def test_default_group_keeps_a_chunk_of_attention_weights_within_two_mib():
    big = EnvConfig(num_customers=1000, num_vehicles=200)
    small = EnvConfig(num_customers=50, num_vehicles=10)
    cfg = ModelConfig.small(variant="fast", embed_dim=64, ff_dim=128)  # 4 heads

    def states(env_cfg):
        env = VRPTW(env_cfg)
        return jax.eval_shape(lambda k: env.reset(k, 1, 1)[0], jax.random.key(0))

    fast_big = PolicyModel.create(cfg, big)
    # 55 steps x 4 heads x 1,000 customers x 4 bytes = 0.88 MB per episode: 2 fit in 2 MiB.
    assert fast_big.auto_group(32, 55, (states(big), None)) == 2
    assert fast_big.auto_group(15, 55, (states(big),)) == 1  # the largest divisor that fits
    # 16 x 4 x 50 x 4 = 12.8 kB: the cap of 128 episodes.
    assert PolicyModel.create(cfg, small).auto_group(256, 16, (states(small),)) == 128
    # A PO view's K2 slots (no states) are its widest candidates: 16 x 4 x 20 x 4 bytes.
    po_env = VRPTW(EnvConfig(num_customers=1000, num_vehicles=200, max_k1=9, max_k2=20))
    po = jax.eval_shape(lambda k: po_env.reset(k, 9, 20)[1].observation, jax.random.key(0))
    assert fast_big.auto_group(256, 16, (po,)) == 128
    transformer = PolicyModel.create(cfg.__class__(variant="transformer"), big)
    assert transformer.auto_group(32, 55, (states(big),)) == 128
