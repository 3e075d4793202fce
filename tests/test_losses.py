"""The pure training losses (SPEC section 5) on hand-worked cases."""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxvrp.train import losses

FMIN = jnp.finfo(jnp.float32).min

# Two episodes of 5 steps; the first ended after 3 decisions, the second after 4. The
# steps after the end hold garbage (as a policy may record), never read.
REWARD = jnp.array([[1.0, -1.0, 2.0, 7.0, 5.0], [0.0, 1.0, 1.0, -1.0, 9.0]])
VALID = jnp.array([[True, True, True, False, False], [True, True, True, True, False]])


def test_reward_to_go_undiscounted_and_discounted_ignore_steps_after_the_end():
    ret = losses.reward_to_go(REWARD, VALID)
    np.testing.assert_array_equal(ret, [[2.0, 1.0, 2.0, 0.0, 0.0], [1.0, 1.0, 0.0, -1.0, 0.0]])
    # discount 0.5: R2 = 2, R1 = -1 + 0.5 * 2 = 0, R0 = 1 + 0.5 * 0 = 1;
    # second: R3 = -1, R2 = 1 - 0.5 = 0.5, R1 = 1 + 0.25 = 1.25, R0 = 0 + 0.625
    disc = losses.reward_to_go(REWARD, VALID, discount=0.5)
    np.testing.assert_allclose(disc, [[1.0, 0.0, 2.0, 0, 0], [0.625, 1.25, 0.5, -1.0, 0]])
    # one episode [T] works the same
    np.testing.assert_array_equal(losses.reward_to_go(REWARD[0], VALID[0]), ret[0])


def test_advantages_and_value_loss_against_the_returns():
    ret = losses.reward_to_go(REWARD, VALID)
    values = jnp.array([[0.5, 0.5, 1.0, 99.0, jnp.nan], [1.0, 0.0, 0.0, 0.0, jnp.inf]])
    adv = losses.advantages(ret, values, VALID)
    np.testing.assert_array_equal(adv, [[1.5, 0.5, 1.0, 0, 0], [0.0, 1.0, 0.0, -1.0, 0]])
    loss, metrics = losses.value_loss(values, ret, VALID)
    # squared errors of the 7 live decisions: 2.25, 0.25, 1, 0, 1, 0, 1
    np.testing.assert_allclose(loss, 5.5 / 7, rtol=1e-6)
    assert set(metrics) == {"value_loss"}
    grad = jax.grad(lambda v: losses.value_loss(v, ret, VALID)[0])(values)
    np.testing.assert_allclose(grad, jnp.where(VALID, -2 * adv / 7, 0.0), rtol=1e-6)


def test_shared_baselines_compare_each_episode_with_the_other_episodes_of_its_instance():
    # groups of 3 consecutive entries: each gets the mean of the other two
    x = jnp.array([1.0, 2.0, 6.0, 0.0, -3.0, 3.0])
    np.testing.assert_array_equal(losses.leave_one_out_mean(x, 3), [4, 3.5, 1.5, 0, 1.5, -1.5])
    # four episodes, two per instance; returns G = R_0 = 2, 1 | 4, 0 (dead steps: garbage)
    reward = jnp.array([[1.0, -1, 2, 9], [0, 1, 9, 9], [4, 0, 0, 0], [0, 9, 9, 9]])
    valid = jnp.array([[1, 1, 1, 0], [1, 1, 0, 0], [1, 1, 1, 1], [1, 0, 0, 0]], bool)
    returns = losses.reward_to_go(reward, valid)
    adv = losses.shared_advantages(returns, valid, 2)
    live = np.asarray(valid, np.float32)
    np.testing.assert_array_equal(adv, live * np.array([[1.0], [-1], [4], [-4]]))
    # with the critic: R_t - V_t - (G_j - V_0^j) of the other episode j
    values = jnp.array(
        [[0.5, 0.0, 1.0, jnp.nan], [2.0, 0.0, jnp.inf, 0], [1, 1, 1, 1], [3, 0, 0, 0]]
    )
    both = losses.shared_advantages(returns, valid, 2, values)
    # episode 0: R = 2, 1, 2; the other's G - V_0 = 1 - 2 = -1; episode 1: R = 1, 1; c = 1.5
    # episode 2: R = 4, 0, 0, 0; c = 0 - 3 = -3; episode 3: R = 0; c = 4 - 1 = 3
    np.testing.assert_array_equal(
        both,
        [[2.5, 2.0, 2.0, 0], [-2.5, -0.5, 0, 0], [6.0, 2.0, 2.0, 2.0], [-6.0, 0, 0, 0]],
    )


def test_policy_gradient_loss_is_the_masked_mean_and_stops_the_advantage_gradient():
    log_prob = jnp.log(jnp.array([[0.5, 0.25, 1.0, 0.1, 0.1], [0.5, 0.5, 0.5, 0.5, 0.5]]))
    adv = jnp.array([[2.0, -1.0, 3.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0, 0.0]])
    loss, _ = losses.policy_gradient_loss(log_prob, adv, VALID)
    expected = -(2 * math.log(0.5) - math.log(0.25) + 0 + 4 * math.log(0.5)) / 7
    np.testing.assert_allclose(loss, expected, rtol=1e-6)
    g_logp, g_adv = jax.grad(lambda lp, a: losses.policy_gradient_loss(lp, a, VALID)[0], (0, 1))(
        log_prob, adv
    )
    np.testing.assert_allclose(g_logp, jnp.where(VALID, -adv / 7, 0.0), rtol=1e-6)
    assert bool(jnp.all(g_adv == 0))


def test_normalized_advantages_have_zero_mean_unit_std_on_live_steps():
    adv = jnp.array([[1.0, 2.0, 3.0, 50.0, 50.0], [4.0, 5.0, 6.0, 7.0, 50.0]])
    z = losses.normalize(adv, VALID)
    live = np.asarray(z)[np.asarray(VALID)]
    np.testing.assert_allclose(live.mean(), 0.0, atol=1e-6)
    np.testing.assert_allclose(live.std(), 1.0, rtol=1e-5)
    assert bool(jnp.all(z[~VALID] == 0))


# ---------------------------------------------------------------- the expert's guidance


def renormalised(expert_logits, po_nodes, po_mask):
    """`losses.renormalised_expert` from the expert's logits over nodes [..., 1+N]: its
    logits gathered at the PO slots' nodes and the logsumexp of all of them (what
    `PolicyModel.logits_at_nodes` computes inside its pass)."""
    at = jnp.take_along_axis(expert_logits, losses.slot_node_ids(po_nodes, po_mask), axis=-1)
    return losses.renormalised_expert(at, jax.nn.logsumexp(expert_logits, axis=-1), po_mask)


# The FO expert's logits over nodes 0..4: the depot, nodes 1, 2, 3 with probabilities
# 0.1, 0.3, 0.4, 0.2, node 4 masked (not pending). The PO view holds the depot, nodes 1
# and 3, then two empty slots.
EXPERT_LOGITS = jnp.array([math.log(0.1), math.log(0.3), math.log(0.4), math.log(0.2), FMIN])
PO_NODES = jnp.array([1, 3, 0, 0])
PO_MASK = jnp.array([True, True, True, False, False])
MU_TILDE = np.array([0.1, 0.3, 0.2, 0.0, 0.0]) / 0.6  # depot, node 1, node 3
PI = np.array([0.5, 0.25, 0.25, 0.0, 0.0])


def _pi_logits():
    return jnp.where(PO_MASK, jnp.log(jnp.asarray(PI) + 1e-30), FMIN)


def test_renormalised_expert_moves_mass_by_node_and_reports_what_falls_outside():
    log_mu, outside = renormalised(EXPERT_LOGITS, PO_NODES, PO_MASK)
    np.testing.assert_allclose(jnp.exp(log_mu), MU_TILDE, atol=1e-6)
    np.testing.assert_allclose(outside, 0.4, rtol=1e-5)  # node 2 is outside the PO view
    assert bool(jnp.all(jnp.exp(log_mu)[~PO_MASK] == 0))
    chex.assert_tree_all_finite(log_mu)


def test_cross_entropy_and_kl_on_a_hand_computed_case():
    log_mu, _ = renormalised(EXPERT_LOGITS, PO_NODES, PO_MASK)
    valid = jnp.array([True])
    ce, metrics = losses.cross_observability_divergence(
        _pi_logits()[None], PO_MASK[None], log_mu[None], valid
    )
    mu = MU_TILDE[:3]
    expected_ce = -np.sum(mu * np.log(PI[:3]))
    h_mu = -np.sum(mu * np.log(mu))
    np.testing.assert_allclose(ce, expected_ce, rtol=1e-5)
    np.testing.assert_allclose(metrics["expert_entropy"], h_mu, rtol=1e-5)
    np.testing.assert_allclose(metrics["kl"], expected_ce - h_mu, rtol=1e-4)
    # d H(mu~||pi) / d logits = pi - mu~ on the valid slots, 0 on the masked ones.
    grad = jax.grad(
        lambda z: losses.cross_observability_divergence(z, PO_MASK[None], log_mu[None], valid)[0]
    )(_pi_logits()[None])[0]
    np.testing.assert_allclose(grad, np.where(PO_MASK, PI - MU_TILDE, 0.0), atol=1e-6)
    # The expert is a constant: no gradient reaches its logits.
    g_expert = jax.grad(
        lambda e: losses.cross_observability_divergence(
            _pi_logits()[None],
            PO_MASK[None],
            renormalised(e, PO_NODES, PO_MASK)[0][None],
            valid,
        )[0]
    )(EXPERT_LOGITS)
    assert bool(jnp.all(g_expert == 0))


def test_kl_is_zero_when_the_policy_equals_the_renormalised_expert():
    log_mu, _ = renormalised(EXPERT_LOGITS, PO_NODES, PO_MASK)
    logits = jnp.where(PO_MASK, log_mu + 3.0, FMIN)  # same distribution, shifted logits
    _, m = losses.cross_observability_divergence(
        logits[None], PO_MASK[None], log_mu[None], jnp.array([True])
    )
    np.testing.assert_allclose(m["kl"], 0.0, atol=1e-6)
    np.testing.assert_allclose(m["cross_entropy"], m["expert_entropy"], rtol=1e-6)


def test_fully_masked_rows_and_dead_steps_keep_losses_and_gradients_finite():
    """A row whose only valid slot is the depot, a row with no valid slot at all (a dead
    step after an episode's end: every logit finfo.min), NaN garbage in dead steps."""
    a = 5
    only_depot = jnp.arange(a) == 0
    masks = jnp.stack([PO_MASK, only_depot, jnp.zeros(a, bool)])  # [T=3, A]
    logits = jnp.stack([_pi_logits(), jnp.where(only_depot, 0.3, FMIN), jnp.full(a, FMIN)])
    expert = jnp.stack([EXPERT_LOGITS, jnp.where(only_depot, 1.0, FMIN), jnp.full(a, FMIN)])
    po_nodes = jnp.stack([PO_NODES, jnp.zeros(4, int), jnp.zeros(4, int)])
    valid = jnp.array([True, True, False])
    reward = jnp.array([1.0, -1.0, jnp.nan])
    values = jnp.array([0.2, 0.1, jnp.nan])

    def total(logits, values):
        log_mu, outside = renormalised(expert, po_nodes, masks)
        ret = losses.reward_to_go(reward, valid)
        adv = losses.normalize(losses.advantages(ret, values, valid), valid)
        logp = losses.chosen_log_prob(logits, jnp.array([1, 0, 0]))
        pg, _ = losses.policy_gradient_loss(logp, adv, valid)
        vl, _ = losses.value_loss(values, ret, valid)
        ce, m = losses.cross_observability_divergence(logits, masks, log_mu, valid)
        ent = losses.policy_entropy(logits, masks, valid)
        return pg + vl + ce + ent + losses.masked_mean(outside, valid), m

    (value, metrics), grads = jax.value_and_grad(total, argnums=(0, 1), has_aux=True)(
        logits, values
    )
    chex.assert_tree_all_finite((value, metrics, grads))
    assert bool(jnp.all(grads[0][2] == 0)) and float(grads[1][2]) == 0.0  # dead step


@pytest.mark.parametrize("divergence, direction", [(3.0, 1), (0.2, -1)])
def test_beta1_rises_above_the_target_and_falls_below(divergence, direction):
    target = 1.0
    log_beta1 = jnp.zeros(())
    opt = optax.adam(1e-2)
    state = opt.init(log_beta1)
    grad_fn = jax.grad(lambda lb: losses.beta1_loss(lb, jnp.asarray(divergence), target)[0])
    for _ in range(5):
        g = grad_fn(log_beta1)
        np.testing.assert_allclose(g, jnp.exp(log_beta1) * (target - divergence), rtol=1e-6)
        step, state = opt.update(g, state)
        new = optax.apply_updates(log_beta1, step)
        assert direction * float(new - log_beta1) > 0
        log_beta1 = new
    _, m = losses.beta1_loss(log_beta1, jnp.asarray(divergence), target)
    np.testing.assert_allclose(m["beta1"], jnp.exp(log_beta1))
    # The divergence is a constant of the beta1 objective.
    g_div = jax.grad(lambda d: losses.beta1_loss(log_beta1, d, target)[0])(jnp.asarray(2.0))
    assert float(g_div) == 0.0


def _old_renormalised_expert(expert_logits, expert_nodes, expert_mask, po_nodes, po_mask):
    """The formula the gather replaced: every PO slot matched with every FO slot by node,
    [..., 1+K2, 1+N'] per decision, on the expert's logits in FO slot order."""
    fmin = jnp.finfo(expert_logits.dtype).min
    zero = jnp.zeros_like(po_nodes[..., :1])
    po = jnp.where(po_mask, jnp.concatenate([zero, po_nodes], -1), -1)
    fo = jnp.where(expert_mask, jnp.concatenate([zero, expert_nodes], -1), -2)
    match = po[..., :, None] == fo[..., None, :]
    moved = jnp.sum(jnp.where(match, expert_logits[..., None, :], 0.0), axis=-1)
    moved = jnp.where(po_mask, moved, fmin)
    log_in = jax.nn.logsumexp(moved, axis=-1)
    log_all = jax.nn.logsumexp(jnp.where(expert_mask, expert_logits, fmin), axis=-1)
    outside = jnp.clip(1.0 - jnp.exp(log_in - log_all), 0.0, 1.0)
    return jax.nn.log_softmax(moved, axis=-1), outside


def test_renormalised_expert_by_gather_equals_the_slot_matching_it_replaced():
    """N = 1,000 customers, a PO view of K2 = 20 slots, 8 decisions: the expert's logits
    over nodes, gathered at the PO nodes, give the distribution and the mass outside
    that the old [1+K2, 1+N] matching gave on the same logits in FO slot order."""
    n, k2, t = 1000, 20, 8
    keys = jax.random.split(jax.random.key(7), 4)
    pending = jax.random.bernoulli(keys[0], 0.6, (t, n))
    raw = 3 * jax.random.normal(keys[1], (t, 1 + n))
    node_valid = jnp.concatenate([jnp.ones((t, 1), bool), pending], -1)
    node_logits = jnp.where(node_valid, raw, FMIN)  # [T, 1+N], slot j = node j
    # The FO view's slots: the pending nodes in a random order (as sorted by distance).
    order = jax.vmap(lambda k, p: jnp.argsort(jnp.where(p, jax.random.uniform(k, (n,)), 2.0)))(
        jax.random.split(keys[2], t), pending
    )
    fo_nodes = jnp.where(jnp.take_along_axis(pending, order, -1), order + 1, 0)  # [T, N]
    fo_mask = jnp.concatenate([jnp.ones((t, 1), bool), fo_nodes > 0], -1)
    fo_logits = jnp.where(fo_mask, jnp.take_along_axis(node_logits, jnp.concatenate(
        [jnp.zeros((t, 1), int), fo_nodes], -1), -1), FMIN)  # fmt: skip
    # The PO view: the first K2 FO slots, the last few of them empty.
    po_nodes = jnp.where(jnp.arange(k2) < k2 - 3, fo_nodes[:, :k2], 0)
    po_mask = jnp.concatenate([jnp.ones((t, 1), bool), po_nodes > 0], -1)
    new = jax.jit(renormalised)(node_logits, po_nodes, po_mask)
    old = jax.jit(_old_renormalised_expert)(fo_logits, fo_nodes, fo_mask, po_nodes, po_mask)
    np.testing.assert_allclose(jnp.exp(new[0]), jnp.exp(old[0]), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(new[1], old[1], rtol=1e-5, atol=1e-6)
    assert bool(jnp.all(new[1] > 0.5))  # most of the expert's mass lies outside 17 slots
