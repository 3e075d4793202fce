"""Pure losses of both training stages (FO expert; MACOPO / MAPG), each `(loss, metrics)`.

Arrays are per decision with the time axis last: [T] for one episode or [B, T] for a
batch (any leading axes); action-slot axes come after it ([..., T, A]). Every mean is
over the live decisions (`Trajectory.valid`) only; nothing recorded at a step after an
episode's end is read. Masked action slots hold `finfo.min` logits (probability 0) and
are excluded by the action mask, so `0 log 0` terms are exactly 0 and never NaN.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """[] mean of `x` over the True entries of `mask` (0 when there are none)."""
    x = jnp.where(mask, x, 0.0)
    return jnp.sum(x) / jnp.maximum(jnp.sum(mask), 1)


def reward_to_go(reward: jax.Array, valid: jax.Array, discount: float = 1.0) -> jax.Array:
    """[..., T] R_t = sum_{s >= t} discount^(s - t) r_s over the live decisions of each
    episode (undiscounted by default); 0 at steps that are not live."""
    reward = jnp.where(valid, reward, 0.0)
    if discount == 1.0:
        returns = jnp.flip(jnp.cumsum(jnp.flip(reward, -1), axis=-1), -1)
    else:

        def back(g, r):
            g = r + discount * g
            return g, g

        rewards = jnp.moveaxis(reward, -1, 0)
        _, returns = jax.lax.scan(back, jnp.zeros_like(rewards[0]), rewards, reverse=True)
        returns = jnp.moveaxis(returns, 0, -1)
    return jnp.where(valid, returns, 0.0)


def advantages(returns: jax.Array, values: jax.Array, valid: jax.Array) -> jax.Array:
    """[..., T] A_t = R_t - V(s_t) on live decisions, 0 elsewhere."""
    return jnp.where(valid, returns - jnp.where(valid, values, 0.0), 0.0)


def leave_one_out_mean(x: jax.Array, group: int) -> jax.Array:
    """[B, ...] for each entry, the mean of the other `group` - 1 entries of its group
    (groups: `group` consecutive entries along the first axis; B a multiple of it)."""
    g = x.reshape(-1, group, *x.shape[1:])
    return ((jnp.sum(g, axis=1, keepdims=True) - g) / (group - 1)).reshape(x.shape)


def shared_advantages(
    returns: jax.Array, valid: jax.Array, group: int, values: jax.Array | None = None
) -> jax.Array:
    """[B, T] advantages against the other episodes of the same instance (the batch's
    `group` consecutive episodes of each instance; `returns` [B, T] the reward-to-go).

    Without `values` (POMO's shared baseline): every live decision of episode i gets
    G_i - b_i, G = R_0 the episode's return and b_i the mean of the other episodes'.
    With `values` [B, T] (the critic's V(s_t), on the returns' scale): R_t - V(s_t) -
    c_i, c_i the mean over the other episodes of G_j - V(s_0^j). Either way the baseline
    of episode i reads only the other episodes (and its own past), never its actions'
    consequences, so the gradient stays unbiased. 0 at steps that are not live."""
    start = returns[:, 0]  # the return of each episode (0 when it has no decision)
    if values is None:
        adv = (start - leave_one_out_mean(start, group))[:, None]
    else:
        values = jnp.where(valid, values, 0.0)
        adv = returns - values - leave_one_out_mean(start - values[:, 0], group)[:, None]
    return jnp.where(valid, adv, 0.0)


def normalize(x: jax.Array, valid: jax.Array, eps: float = 1e-8) -> jax.Array:
    """`x` standardised over its live entries (mean 0, std 1), 0 elsewhere."""
    mean = masked_mean(x, valid)
    std = jnp.sqrt(masked_mean((x - mean) ** 2, valid))
    return jnp.where(valid, (x - mean) / (std + eps), 0.0)


def chosen_log_prob(logits: jax.Array, slot: jax.Array) -> jax.Array:
    """[..., T] log pi(slot) from logits [..., T, A] and chosen slots [..., T]."""
    logp = jax.nn.log_softmax(logits, axis=-1)
    return jnp.take_along_axis(logp, slot[..., None].astype(jnp.int32), axis=-1)[..., 0]


def policy_gradient_loss(
    log_prob: jax.Array, advantage: jax.Array, valid: jax.Array
) -> tuple[jax.Array, dict]:
    """-E[log pi(a|o) sg(A)] over live decisions."""
    log_prob = jnp.where(valid, log_prob, 0.0)  # what a dead step holds never reaches a gradient
    advantage = jnp.where(valid, advantage, 0.0)
    loss = -masked_mean(log_prob * jax.lax.stop_gradient(advantage), valid)
    return loss, {"pg_loss": loss}


def value_loss(values: jax.Array, targets: jax.Array, valid: jax.Array) -> tuple[jax.Array, dict]:
    """E[(target - V)^2] over live decisions (the beta2 term, unweighted)."""
    values = jnp.where(valid, values, 0.0)  # what a dead step holds never reaches a gradient
    targets = jnp.where(valid, targets, 0.0)
    loss = masked_mean((targets - values) ** 2, valid)
    return loss, {"value_loss": loss}


def policy_entropy(logits: jax.Array, action_mask: jax.Array, valid: jax.Array) -> jax.Array:
    """[] mean entropy of pi over live decisions (masked slots contribute 0)."""
    logp = jax.nn.log_softmax(logits, axis=-1)
    ent = -jnp.sum(jnp.where(action_mask, jnp.exp(logp) * logp, 0.0), axis=-1)
    return masked_mean(ent, valid)


def allowed(logits: jax.Array) -> jax.Array:
    """[..., A] bool: the slots a policy may choose, those whose logits are not
    `finfo.min` (the policy's action mask, depot guard included, as its logits carry
    it)."""
    return logits > jnp.finfo(logits.dtype).min


def slot_node_ids(po_nodes: jax.Array, po_mask: jax.Array) -> jax.Array:
    """[..., 1+K2] int: the node behind each PO action slot (slot 0 the depot = node 0;
    masked slots also 0) from `customer_nodes` [..., K2] and `action_mask` [..., 1+K2]."""
    nodes = jnp.concatenate([jnp.zeros_like(po_nodes[..., :1]), po_nodes], -1)
    return jnp.where(po_mask, nodes, 0)


def renormalised_expert(
    at_po: jax.Array, log_all: jax.Array, po_mask: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """(log mu~ [..., 1+K2], mass outside [...]): the expert's distribution over the PO
    action set, renormalised, and the probability mass it puts outside that set.

    `at_po` [..., 1+K2] are the expert's logits (FO view, `finfo.min` where it may not
    go) at the nodes of the PO slots (`slot_node_ids`; `PolicyModel.logits_at_nodes`
    gathers them), `log_all` [...] the logsumexp of all its logits, `po_mask` [..., 1+K2]
    the PO action mask (slot 0 the depot). The renormalised distribution needs only the
    logits at the PO nodes (the normaliser over every node cancels); masked PO slots get
    `finfo.min` before the log-softmax, so their mu~ is exactly 0. Only the diagnostic
    (the mass outside) reads `log_all`. A stop-gradient constant (the expert is frozen).
    """
    at_po, log_all = jax.lax.stop_gradient((at_po, log_all))
    moved = jnp.where(po_mask, at_po, jnp.finfo(at_po.dtype).min)
    log_in = jax.nn.logsumexp(moved, axis=-1)
    outside = jnp.clip(1.0 - jnp.exp(log_in - log_all), 0.0, 1.0)
    return jax.nn.log_softmax(moved, axis=-1), outside


def cross_observability_divergence(
    logits: jax.Array, action_mask: jax.Array, log_mu: jax.Array, valid: jax.Array
) -> tuple[jax.Array, dict]:
    """H(mu~ || pi) = -sum_a mu~(a) log pi(a) averaged over live decisions, and KL.

    `logits` [..., T, A] of the PO policy pi with `action_mask` [..., T, A]; `log_mu`
    [..., T, A] the renormalised expert over the same slots (`renormalised_expert`),
    held constant. 0 log 0 = 0: slots where mu~ is 0 contribute nothing.

    Metrics (means over live decisions): `cross_entropy` H(mu~ || pi), `kl`
    KL(mu~ || pi) = H(mu~ || pi) - H(mu~) (the same gradient), `expert_entropy` H(mu~).
    """
    log_mu = jax.lax.stop_gradient(log_mu)
    mu = jnp.where(action_mask, jnp.exp(log_mu), 0.0)
    log_pi = jax.nn.log_softmax(logits, axis=-1)
    ce = -jnp.sum(jnp.where(mu > 0, mu * log_pi, 0.0), axis=-1)
    h_mu = -jnp.sum(jnp.where(mu > 0, mu * log_mu, 0.0), axis=-1)
    cross_entropy = masked_mean(ce, valid)
    kl = masked_mean(ce - h_mu, valid)
    return cross_entropy, {
        "cross_entropy": cross_entropy,
        "kl": kl,
        "expert_entropy": masked_mean(h_mu, valid),
    }


def beta1_loss(
    log_beta1: jax.Array, divergence: jax.Array, target: float
) -> tuple[jax.Array, dict]:
    """J(beta1) = beta1 (target - sg(D)), beta1 = exp(log beta1) (paper eq. 19).

    Its gradient in log beta1 is beta1 (target - D): minimising it raises beta1 while the
    divergence D is above the target and lowers it once D is below."""
    beta1 = jnp.exp(log_beta1)
    loss = beta1 * (target - jax.lax.stop_gradient(divergence))
    return loss, {"beta1_loss": loss, "beta1": beta1}


def imitation_loss(logits: jax.Array, label: jax.Array, valid: jax.Array) -> tuple[jax.Array, dict]:
    """-E[log pi(label)] over the live decisions whose label the policy may choose (the
    cross-entropy toward a one-hot guide: DAgger, `jaxvrp.train.imitation`).

    `logits` [..., T, A], `label` [..., T] the guide's slots. A label outside the
    policy's allowed slots (`allowed`) has no finite log-probability: it is left out and
    counted (`outside`). Metrics (means over the live decisions): `imitation_loss`,
    `accuracy` (the label is the policy's most likely slot), `outside`."""
    label = label.astype(jnp.int32)
    inside = jnp.take_along_axis(allowed(logits), label[..., None], axis=-1)[..., 0]
    used = valid & inside
    log_prob = jnp.where(used, chosen_log_prob(logits, label), 0.0)
    loss = -masked_mean(log_prob, used)
    hit = jnp.argmax(logits, axis=-1) == label
    return loss, {
        "imitation_loss": loss,
        "accuracy": masked_mean(hit.astype(jnp.float32), used),
        "outside": masked_mean((~inside).astype(jnp.float32), valid),
    }
