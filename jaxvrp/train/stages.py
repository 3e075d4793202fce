"""The training stages as pure functions: one iteration is a rollout of the sampling
policy (the shared `rollout`), the frozen expert's forward (MACOPO), the forward and
backward of the loss through `PolicyModel.apply_batch`, and the optimiser updates of
the parameters and of log beta1 (the losses: the Training page of the docs).

- stage 1 (`expert`): the actor and the critic on the FO view. Its episodes run with
  k = (M-1, N) and the expert acts on the FO view in node order (`VRPTW.observe_nodes`);
  its log-probabilities are over nodes (the logits' slot j is node j).
- stage 2 (`macopo`): the actor on the PO view (k1, k2 drawn per instance, its own
  K2 slots), the centralized critic on the FO view of the same states (one
  `apply_batch` pass), the expert on the FO view, its distribution renormalised over
  the PO action set from its logits at the PO nodes.
- `mapg`: stage 2 with beta1 = 0: no expert forward and no beta1 update.

The FO view of every decision is rebuilt in the training pass from the recorded states
(`Trajectory.state`: O(N + M) numbers per decision), never stored as N slots of
features.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.sharding import Mesh

from jaxvrp import parallel
from jaxvrp.env.dynamics import VRPTW
from jaxvrp.env.rollout import episode_outcomes, rollout
from jaxvrp.env.symmetry import symmetric_instance
from jaxvrp.policy.model import ModelPolicy, PolicyModel
from jaxvrp.train import losses
from jaxvrp.train.config import TrainConfig

Params = Any


@struct.dataclass
class TrainState:
    """Everything a training run carries from one iteration to the next (and saves)."""

    params: Params  # the trained policy / critic
    opt_state: Any  # its optimiser state
    log_beta1: jax.Array  # [] float32: log of the divergence weight (MACOPO)
    beta1_opt_state: Any  # the optimiser state of log beta1
    key: jax.Array  # [2] uint32: raw PRNG key data (a plain array, so it checkpoints)
    iteration: jax.Array  # [] int32: iterations done


@dataclasses.dataclass(frozen=True)
class Stage:
    """One stage of `config` for its model (and the frozen expert's, for MACOPO)."""

    config: TrainConfig
    model: PolicyModel  # on `config.stage_env`
    expert: PolicyModel | None = None  # MACOPO only (the frozen expert's network)

    @classmethod
    def create(cls, config: TrainConfig, expert_model: PolicyModel | None = None) -> Stage:
        model = PolicyModel.create(config.model, config.stage_env)
        return cls(config, model, expert_model if config.stage == "macopo" else None)

    @property
    def env(self) -> VRPTW:
        return VRPTW(self.config.stage_env)

    def optimizer(self) -> optax.GradientTransformation:
        cfg = self.config
        lr, n = cfg.learning_rate, cfg.iterations
        if cfg.lr_schedule == "linear":
            lr = optax.linear_schedule(lr, 0.0, n)
        elif cfg.lr_schedule == "cosine":
            lr = optax.cosine_decay_schedule(lr, n)
        adam = optax.adam(lr)
        if cfg.max_grad_norm is None:
            return adam
        return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), adam)

    def beta1_optimizer(self) -> optax.GradientTransformation:
        return optax.adam(self.config.beta1_learning_rate)

    def init(self, key: jax.Array, params: Params | None = None) -> TrainState:
        """The state before the first iteration: fresh parameters from `key` unless
        `params` are given (e.g. the expert's; copied, since a training chunk donates
        its state's buffers). Consumes `key`."""
        key, sub = jax.random.split(key)
        params = self.model.init(sub) if params is None else jax.tree.map(jnp.copy, params)
        log_beta1 = jnp.log(jnp.asarray(self.config.beta1_init, jnp.float32))
        return TrainState(
            params=params,
            opt_state=self.optimizer().init(params),
            log_beta1=log_beta1,
            beta1_opt_state=self.beta1_optimizer().init(log_beta1),
            key=jax.random.key_data(key),
            iteration=jnp.zeros((), jnp.int32),
        )

    # ------------------------------------------------------------------ one iteration

    def sample_ks(self, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Per-instance k1, k2 [num_instances], each uniform on its range. Consumes
        `key`."""
        (k1_lo, k1_hi), (k2_lo, k2_hi) = self.config.ks
        b = self.config.num_instances
        a, c = jax.random.split(key)
        k1 = jax.random.randint(a, (b,), k1_lo, k1_hi + 1, jnp.int32)
        k2 = jax.random.randint(c, (b,), k2_lo, k2_hi + 1, jnp.int32)
        return k1, k2

    def instances(self, k_generate: jax.Array, k_ks: jax.Array):
        """The batch's instances [B] and their (k1, k2) [B]: `num_instances` fresh ones
        (from `k_generate`; k from `k_ks`), each repeated `rollouts_per_instance` = K
        times in a row (with `augment`, copy j under the map's symmetry j mod 8).
        Consumes both keys."""
        cfg, env = self.config, self.env
        mesh = self.mesh() if cfg.num_devices > 1 else None
        k1, k2 = parallel.constrain_batch(self.sample_ks(k_ks), mesh)
        keys = parallel.constrain_batch(jax.random.split(k_generate, cfg.num_instances), mesh)
        instances = jax.vmap(env.generate)(keys)
        k = cfg.rollouts_per_instance
        if k > 1:
            instances, k1, k2 = jax.tree.map(lambda x: jnp.repeat(x, k, 0), (instances, k1, k2))
        if cfg.augment:
            index = jnp.tile(jnp.arange(k, dtype=jnp.int32), cfg.num_instances)
            move = functools.partial(symmetric_instance, grid_size=env.config.grid_size)
            instances = jax.vmap(move)(instances, index)
        return parallel.constrain_batch((instances, k1, k2), mesh)

    def collect(self, params: Params, key: jax.Array):
        """A batch of fresh episodes played by the sampling policy. Consumes `key`.
        Returns (initial states [B], final states [B], trajectory [B, T]), B =
        `batch_size` (`instances`: K consecutive episodes per instance); with
        `num_devices` > 1 every per-episode array is split over `mesh()` along B (each
        device plays `config.device_batch_size` of them)."""
        env, stage2 = self.env, self.config.stage != "expert"
        k_generate, k_ks, k_roll = jax.random.split(key, 3)
        mesh = self.mesh() if self.config.num_devices > 1 else None
        instances, k1, k2 = self.instances(k_generate, k_ks)
        states, timesteps = parallel.constrain_batch(jax.vmap(env.init)(instances, k1, k2), mesh)
        view = "po" if stage2 else "fo"
        policy = ModelPolicy(self.model, params, view=view, record_logits=False)
        final, _, traj = rollout(
            env,
            policy,
            k_roll,
            states,
            timesteps,
            policy.init_carry(states),
            record_observations=stage2,
            record_states=True,
        )
        return states, final, traj

    def expert_log_probs(self, expert_params: Params, instances, traj):
        """(log mu~ [B, T, 1+K2], mass outside the PO set [B, T]) of the frozen expert,
        from its logits over the nodes of the FO view of the recorded states."""
        if self.expert is None:
            raise ValueError("stage 'macopo' needs the expert's model (Stage.create(..., expert))")
        obs = traj.observation
        nodes = losses.slot_node_ids(obs.customer_nodes, obs.action_mask)  # [B, T, 1+K2]
        at_po, log_all = self.expert.logits_at_nodes(
            expert_params, instances, traj.state, nodes, traj.valid,
            shards=self.config.num_devices,
        )  # fmt: skip
        return losses.renormalised_expert(at_po, log_all, obs.action_mask)

    def loss(self, params, instances, traj, log_mu, beta1):
        """The stage's loss of one batch (beta1 a constant; `log_mu` None without an
        expert): (loss, metrics)."""
        cfg = self.config
        valid = traj.valid
        if cfg.stage == "expert":  # the FO view of the states, logits over nodes
            view, critic_view, chosen = traj.state, None, traj.action
        else:  # the PO view's slots; the critic on the FO view of the states
            view, critic_view, chosen = traj.observation, traj.state, traj.info["slot"]
        logits, values = self.model.apply_batch(
            params, instances, view, valid, critic_observations=critic_view,
            shards=cfg.num_devices,
        )  # fmt: skip
        allowed = losses.allowed(logits)
        returns = losses.reward_to_go(traj.reward, valid, cfg.discount)
        if cfg.baseline == "critic":
            adv = losses.advantages(returns, cfg.return_scale * values, valid)
        else:
            critic = cfg.return_scale * values if cfg.baseline == "both" else None
            adv = losses.shared_advantages(returns, valid, cfg.rollouts_per_instance, critic)
        if cfg.normalize_advantages:
            adv = losses.normalize(adv, valid)
        log_prob = losses.chosen_log_prob(logits, chosen)
        pg, metrics = losses.policy_gradient_loss(log_prob, adv, valid)
        vl, m = losses.value_loss(values, returns / cfg.return_scale, valid)
        metrics |= m
        loss = pg + cfg.beta2 * vl
        if log_mu is not None:
            ce, m = losses.cross_observability_divergence(logits, allowed, log_mu, valid)
            metrics |= m
            loss = loss + beta1 * ce
        metrics["entropy"] = losses.policy_entropy(logits, allowed, valid)
        metrics["loss"] = loss
        return loss, metrics

    def gradients(self, params, log_beta1, expert_params, key):
        """The loss's gradient on one fresh batch of `batch_size` episodes: (grads,
        metrics). Consumes `key`."""
        states, final, traj = self.collect(params, key)
        instances = states.instance
        macopo = self.config.stage == "macopo"
        log_mu, outside = (None, None)
        if macopo:
            log_mu, outside = self.expert_log_probs(expert_params, instances, traj)
        beta1 = jnp.exp(log_beta1) if macopo else jnp.zeros((), jnp.float32)
        grads, metrics = jax.grad(self.loss, has_aux=True)(params, instances, traj, log_mu, beta1)
        if macopo:
            metrics["expert_mass_outside"] = losses.masked_mean(outside, traj.valid)
        metrics |= episode_metrics(final, traj)
        metrics["beta1"] = beta1
        return grads, metrics

    def update(self, state: TrainState, expert_params: Params | None = None):
        """One training iteration: (new state, metrics of the batch). The same program
        for any `num_devices`: the episodes are split over the devices (`collect`), the
        parameters replicated, and XLA reduces the loss's means and the gradient over
        the whole batch, so every device applies the one global update."""
        key = jax.random.wrap_key_data(state.key)
        key, k_collect = jax.random.split(key)
        grads, metrics = self.gradients(state.params, state.log_beta1, expert_params, k_collect)
        return self.apply_gradients(state, grads, metrics, key)

    def apply_gradients(self, state: TrainState, grads, metrics, key):
        """The optimiser steps of the parameters and of log beta1 (MACOPO; its
        divergence from `metrics`): (new state with `key`, metrics)."""
        cfg = self.config
        updates, opt_state = self.optimizer().update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        log_beta1, beta1_opt_state = state.log_beta1, state.beta1_opt_state
        metrics = dict(metrics)
        if cfg.stage == "macopo":
            divergence = metrics["kl"] if cfg.divergence == "kl" else metrics["cross_entropy"]
            beta_grad, m = jax.grad(losses.beta1_loss, has_aux=True)(
                state.log_beta1, divergence, cfg.target_divergence
            )
            metrics |= {"beta1_loss": m["beta1_loss"], "divergence": divergence}
            step, beta1_opt_state = self.beta1_optimizer().update(beta_grad, beta1_opt_state)
            log_beta1 = optax.apply_updates(log_beta1, step)
        metrics["grad_norm"] = jnp.sqrt(sum(jnp.sum(g * g) for g in jax.tree.leaves(grads)))
        new_state = TrainState(
            params=params,
            opt_state=opt_state,
            log_beta1=log_beta1,
            beta1_opt_state=beta1_opt_state,
            key=jax.random.key_data(key),
            iteration=state.iteration + 1,
        )
        return new_state, metrics

    def run_chunk(self, state: TrainState, expert_params: Params | None, length: int):
        """`length` iterations as one `lax.scan`: (state, metrics [length, ...]). Jit it
        with `length` static (`jit_chunk` does, with the shardings and donation)."""
        return jax.lax.scan(lambda s, _: self.update(s, expert_params), state, None, length)

    def jit_chunk(self, donate: bool = True):
        """`run_chunk` jitted: `chunk(state, expert_params, length)`. With `num_devices`
        > 1 its inputs and outputs are replicated on `mesh()` (the batch is split
        inside, `collect`). With `donate` the input state's buffers are reused for the
        output state (parameters and optimiser states are updated in place, never
        copied per chunk): the caller must not use the state it passed in again."""
        kw: dict[str, Any] = {"static_argnums": 2}
        if donate:
            kw["donate_argnums"] = 0
        if self.config.num_devices > 1:
            rep = parallel.replicated(self.mesh())
            kw |= {"in_shardings": (rep, rep), "out_shardings": rep}
        return jax.jit(self.run_chunk, **kw)

    # ------------------------------------------------------------------ devices

    def mesh(self) -> Mesh:
        """The 1-D data-parallel mesh of the first `num_devices` devices."""
        return parallel.make_mesh(self.config.num_devices)

    def replicate(self, tree):
        """`tree` placed whole on every device of `mesh()` (unchanged with one device)."""
        if self.config.num_devices == 1:
            return tree
        return parallel.put_replicated(tree, self.mesh())


def episode_metrics(final, traj) -> dict[str, jax.Array]:
    """Batch means of the episode outcomes: total reward, served / late / expired
    customers, live decisions (and the longest episode's), invalid actions."""
    out = episode_outcomes(final, traj)
    mean = lambda x: jnp.mean(x.astype(jnp.float32))  # noqa: E731
    return {
        "reward": jnp.mean(out["reward"]),
        "served": mean(out["served"]),
        "late": mean(out["late"]),
        "expired": mean(out["expired"]),
        "decisions": mean(out["decisions"]),
        # the rollout's scan does work up to the batch's longest episode
        "max_decisions": jnp.max(out["decisions"]).astype(jnp.float32),
        "invalid_actions": mean(out["invalid"]),
    }
