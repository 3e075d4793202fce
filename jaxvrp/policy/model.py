"""The learned policy as plain functions: parameters in, logits and value out.

`make_policy(model_config, env_config, key) -> (params, apply)` is the stable public
contract: `apply(params, observation) -> (logits [1+K2], value [])` is a pure function of
ONE observation (vmap it for batches); callers need no Flax. `PolicyModel` exposes the
rest: the per-episode cache of the `fast` variant and rollout policies that sample or
decode greedily.

One architecture, three roles:

- PO policy: `apply(params, timestep.observation)` (the acting vehicle's k-NN view);
- FO expert: `apply(expert_params, env.observe_full(state))`, its own parameter set;
- centralized critic: the value of `apply(params, env.observe_full(state))`. With
  `ModelConfig.share_value` (default, the paper's shared loss) it is the same trunk as
  the policy; otherwise a critic trunk of its own inside `params`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from jaxvrp.env.config import EnvConfig
from jaxvrp.env.dynamics import VRPTW
from jaxvrp.env.types import Instance, Observation, State, TimeStep
from jaxvrp.policy.config import ModelConfig
from jaxvrp.policy.features import Scales
from jaxvrp.policy.network import EpisodeCache, PolicyNetwork

Params = Any  # a plain nested dict of float32 arrays


@dataclasses.dataclass(frozen=True)
class PolicyModel:
    """A policy / critic network for one `EnvConfig`, as pure functions of `params`."""

    model_config: ModelConfig  # resolved: variant "fast" or "transformer"
    env_config: EnvConfig

    @classmethod
    def create(cls, model_config: ModelConfig, env_config: EnvConfig) -> PolicyModel:
        return cls(model_config.resolved(), env_config)

    @property
    def network(self) -> PolicyNetwork:
        return self._network(matmul=False)

    def _network(self, matmul: bool) -> PolicyNetwork:
        cfg = self.env_config
        return PolicyNetwork(self.model_config, Scales.of(cfg), cfg.num_customers, matmul)

    def init(self, key: jax.Array) -> Params:
        """Fresh parameters (a plain pytree). Consumes `key`."""
        env = VRPTW(self.env_config)

        def init(key):
            key, sub = jax.random.split(key)
            _, timestep = env.reset(sub, self.env_config.K1, self.env_config.K2)
            return self.network.init(key, timestep.observation)["params"]

        return dict(jax.jit(init)(key))

    def apply(self, params: Params, observation: Observation) -> tuple[jax.Array, jax.Array]:
        """(logits [1+K2] with `finfo.min` on masked slots, value []) of one observation."""
        return self.network.apply({"params": params}, observation)

    def init_cache(self, params: Params, instance: Instance) -> EpisodeCache | None:
        """What can be computed once per episode for one instance (`fast`: each
        customer's keys and values from its own static data; `transformer`: None)."""
        return self.network.apply({"params": params}, instance, method=PolicyNetwork.encode)

    def apply_cached(
        self, params: Params, cache: EpisodeCache | None, observation: Observation
    ) -> tuple[jax.Array, jax.Array]:
        """`apply` with the per-episode cache: the same function of `observation` (equal
        up to float rounding); customers outside the observation are masked out."""
        return self.network.apply(
            {"params": params}, cache, observation, method=PolicyNetwork.decode
        )

    def apply_episode(
        self, params: Params, instance: Instance, observations: Observation
    ) -> tuple[jax.Array, jax.Array]:
        """(logits [T, 1+K2], values [T]) of T observations [T, ...] of one episode on
        `instance`: the cache once, then every decision. The same function as `apply`
        per observation, with kernels that turn the T decisions into matrix products
        (for the training pass and its gradients)."""
        net = self._network(matmul=True)
        variables = {"params": params}
        cache = net.apply(variables, instance, method=PolicyNetwork.encode)
        return net.apply(variables, cache, observations, method=PolicyNetwork.decode_many)

    def apply_batch(
        self,
        params: Params,
        instances: Instance,
        observations: Observation,
        valid: jax.Array | None = None,
        critic_observations: Observation | None = None,
        chunk: int | None = None,
        group: int | None = None,
        remat: bool = True,
        shards: int = 1,
    ) -> tuple[jax.Array, jax.Array]:
        """(logits [B, T, A], values [B, T]) of a batch of recorded episodes:
        `instances` [B], `observations` [B, T, ...] (e.g. `Trajectory.observation`),
        `valid` [B, T] (default: all) marking the live decisions. With
        `critic_observations` [B, T, ...] (another view of the same states), the values
        are those of the centralized critic on that view, computed in the same pass as
        the logits (training stage 2, MACOPO / MAPG).

        Either view may be given as the recorded states instead (`Trajectory.state`,
        [B, T, ...] without their instance): each decision then reads the FO view of its
        state in node order (`VRPTW.observe_nodes`), built in the pass from the state
        and the instance, so a rollout need not store N slots of features per decision.
        Logits over a view of K2 slots have A = 1+K2; over a state's node-order view
        A = 1+N, slot j = node j (the depot at 0).

        Only live decisions cost: the episodes are sorted by their number of live
        decisions and split into groups of `group` (a divisor of B; else one group;
        default `auto_group`: for `fast`, as many episodes as keep a chunk's attention
        weights within a core's cache); each group builds its per-episode caches, then
        runs its decisions in time
        chunks of `chunk` steps (default `auto_chunk(T)`: 16 for short episodes, up to
        64 for long ones), stopping after the chunk holding its longest episode's
        last live decision. Outputs at steps that no chunk ran are 0; every live
        decision is computed. Differentiable (each chunk is rematerialised in the
        backward pass unless `remat=False`); jit it at the call site.

        `shards` S (a divisor of B; data parallelism over S devices, the batch split
        into S contiguous parts, one per device): the sorting and grouping happen within
        each part, group g of every part running together (vmapped), so no episode
        leaves its device (a global sort would gather the whole batch onto each). The
        outputs at live decisions do not depend on S.
        """

        def decode(net, variables, cache, instance, views):
            obs, critic_obs = (self._observations(instance, v) for v in views)
            if critic_obs is None:
                return net.apply(variables, cache, obs, method=PolicyNetwork.decode_many)
            return net.apply(variables, cache, obs, critic_obs, method=PolicyNetwork.decode_pair)

        views = (observations, critic_observations)
        kw = {"chunk": chunk, "group": group, "remat": remat, "shards": shards}
        return self._episodes_pass(params, instances, views, valid, decode, **kw)

    def logits_at_nodes(
        self,
        params: Params,
        instances: Instance,
        states: State,
        nodes: jax.Array,
        valid: jax.Array | None = None,
        chunk: int | None = None,
        group: int | None = None,
        shards: int = 1,
    ) -> tuple[jax.Array, jax.Array]:
        """(logits [B, T, A] at `nodes` [B, T, A], log-normaliser [B, T]) of the policy on
        the FO view of recorded states [B, T, ...] (`Trajectory.state`, node order): its
        logits at the given node ids (0 the depot; e.g. each decision's PO slots), and
        the logsumexp of all its 1+N logits, gathered and reduced inside the pass (no
        [B, T, 1+N] array of logits is formed; MACOPO's frozen expert). The grouping and
        chunks of `apply_batch`, forward only (no rematerialisation)."""

        def decode(net, variables, cache, instance, views):
            state, at = views
            obs = self._observations(instance, state)
            logits, _ = net.apply(variables, cache, obs, method=PolicyNetwork.decode_many)
            return jnp.take_along_axis(logits, at, axis=-1), jax.nn.logsumexp(logits, axis=-1)

        kw = {"chunk": chunk, "group": group, "remat": False, "shards": shards}
        return self._episodes_pass(params, instances, (states, nodes), valid, decode, **kw)

    def _episodes_pass(self, params, instances, views, valid, decode, chunk, group, remat, shards):
        """The outputs [B, T, ...] of `decode(net, variables, cache, instance, views
        [T', ...])` (the training network, its variables, one episode's cache, instance
        and views) for every episode of a batch ([B] instances, `views` a pytree of
        [B, T, ...] arrays, `valid` [B, T]), by groups of episodes sorted by length and
        in time chunks, as `apply_batch` describes."""
        first = next(x for x in jax.tree.leaves(views) if x is not None)
        b, t = valid.shape if valid is not None else first.shape[:2]
        # Recorded states' statuses as int8 ([B, T, N] codes 0..5: a quarter of the bytes
        # that the sorting and chunking copy); `_observations` widens them back.
        views = jax.tree.map(
            lambda v: v.replace(status=v.status.astype(jnp.int8)) if isinstance(v, State) else v,
            views,
            is_leaf=lambda v: isinstance(v, State),
        )
        if not (isinstance(shards, int) and shards >= 1 and b % shards == 0):
            raise ValueError(f"shards must be an int >= 1 dividing the batch {b}; got {shards!r}")
        valid = jnp.ones((b, t), bool) if valid is None else valid
        chunk = max(1, min(auto_chunk(t) if chunk is None else chunk, t))
        part = b // shards  # episodes per shard
        if group is None:
            group = self.auto_group(part, chunk, views)
        group = group if 0 < group <= part and part % group == 0 else part
        groups = part // group
        num_chunks = -(-t // chunk)
        pad = num_chunks * chunk - t
        if pad:  # repeat the last step, marked invalid
            views = jax.tree.map(
                lambda x: jnp.concatenate([x, jnp.repeat(x[:, -1:], pad, axis=1)], axis=1),
                views,
            )
            valid = jnp.concatenate([valid, jnp.zeros((b, pad), bool)], axis=1)
        # Live steps of an episode: up to its last valid decision.
        steps = jnp.max(jnp.where(valid, jnp.arange(1, t + pad + 1), 0), axis=1)  # [B]
        steps = steps.reshape(shards, part)
        order = jnp.argsort(-steps, axis=1, stable=True)  # [S, part], longest first
        net = self._network(matmul=True)
        variables = {"params": params}
        # [S, G] caches and instances, [S, G, chunk] views
        batched = jax.vmap(jax.vmap(lambda *a: decode(net, variables, *a)))
        encode = jax.vmap(jax.vmap(lambda i: net.apply(variables, i, method=PolicyNetwork.encode)))

        def run_group(args):
            insts, views, longest = args  # [S, G], [nC, S, G, chunk, ...], [] (over S)
            caches = encode(insts)
            first = jax.tree.map(lambda x: x[0], views)
            shapes = jax.eval_shape(batched, caches, insts, first)

            def skip(caches, part):
                return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

            def run(i, part):
                return jax.lax.cond(
                    i * chunk < longest, lambda c, p: batched(c, insts, p), skip, caches, part
                )

            # Rematerialise the whole chunk, `cond` included, with the group's caches
            # closed over: they stay loop-invariant residuals of the map (a checkpoint
            # inside the `cond` made them residuals of every chunk, copied per chunk).
            if remat:
                run = jax.checkpoint(run)
            return jax.lax.map(lambda a: run(*a), (jnp.arange(num_chunks), views))

        def sort(x):  # [B, ...] -> [S, part, ...], each part longest first
            x = x.reshape(shards, part, *x.shape[1:])
            return jax.vmap(lambda v, o: v[o])(x, order)

        def by_group(x):  # [B, ...] -> [nG, S, G, ...]
            x = sort(x).reshape(shards, groups, group, *x.shape[1:])
            return jnp.swapaxes(x, 0, 1)

        def by_chunk(x):  # [B, T', ...] -> [nG, nC, S, G, chunk, ...]
            x = by_group(x).reshape(groups, shards, group, num_chunks, chunk, *x.shape[2:])
            return jnp.moveaxis(x, 3, 1)

        # A group's chunks run while any of its S parts has live steps left.
        longest = jnp.max(sort(steps.reshape(b)).reshape(shards, groups, group)[:, :, 0], axis=0)
        inputs = (jax.tree.map(by_group, instances), jax.tree.map(by_chunk, views), longest)
        out = jax.lax.map(run_group, inputs)  # [nG, nC, S, G, chunk, ...]

        def unsort(x):  # -> [B, T, ...] in the input order
            rest = x.shape[5:]
            x = jnp.moveaxis(x, 1, 3).reshape(groups, shards, group, num_chunks * chunk, *rest)
            x = jnp.swapaxes(x, 0, 1).reshape(shards, part, num_chunks * chunk, *rest)
            inverse = jnp.argsort(order, axis=1)
            return jax.vmap(lambda v, o: v[o])(x, inverse).reshape(b, *x.shape[2:])[:, :t]

        return jax.tree.map(unsort, out)

    def auto_group(self, part: int, chunk: int, views) -> int:
        """The default episodes per group of `apply_batch`: 128 for `transformer` (an
        accelerator's variant: wide kernels); for `fast` the largest divisor of `part`
        (<= 128) whose chunk of attention weights, group x chunk x heads x candidates
        float32 numbers, fits in 2 MiB (a core's L2 cache), the candidates those of the
        widest view (N for recorded states, else K2). On a 2-core CPU, at N = 1,000 a
        critic's gradient cost 155 us per decision in groups of 32 episodes and 86-104
        in groups of 1 to 4; at N = 50 the rule keeps groups of 128."""
        if self.model_config.variant != "fast":
            return 128
        widest = max(
            self.env_config.num_customers if isinstance(v, State) else v.customer_nodes.shape[-1]
            for v in views
            if isinstance(v, State | Observation)
        )
        per_episode = chunk * self.model_config.num_heads * widest * 4  # bytes
        fits = max(1, min(128, (2 << 20) // per_episode))
        return max(g for g in range(1, fits + 1) if part % g == 0)

    def _observations(self, instance: Instance, view):
        """T observations [T, ...] of a view of one episode: the view itself, or for
        recorded states [T, ...] (instance None) their FO views in node order."""
        if not isinstance(view, State):
            return view
        env = VRPTW(self.env_config)
        view = view.replace(status=view.status.astype(jnp.int32))  # `_episodes_pass` narrows it
        return jax.vmap(lambda s: env.observe_nodes(s.replace(instance=instance)))(view)

    def num_params(self, params: Params) -> int:
        return sum(int(x.size) for x in jax.tree.leaves(params))


def auto_chunk(steps: int) -> int:
    """The time chunk of `apply_batch` for episodes of `steps` steps: 16, or steps / 40
    for long episodes (at most 64). Every chunk pays a fixed price per episode (its
    part of the gradient of the per-episode cache, O(N D), and its bookkeeping), so long
    episodes, whose chunks are many and whose last chunk wastes little, take longer
    ones."""
    return min(64, max(16, steps // 40))


def make_policy(
    model_config: ModelConfig, env_config: EnvConfig, key: jax.Array
) -> tuple[Params, Callable[[Params, Observation], tuple[jax.Array, jax.Array]]]:
    """(params, apply) for `env_config`: `apply(params, observation) -> (logits [1+K2],
    value [])`, pure and single-observation (the stable public contract). Consumes `key`."""
    model = PolicyModel.create(model_config, env_config)
    return model.init(key), model.apply


# ---------------------------------------------------------------- decisions


def slot_nodes(observation: Observation) -> jax.Array:
    """[1+K2] int32: the node behind each action slot (slot 0 = depot = node 0)."""
    return jnp.concatenate([jnp.zeros((1,), jnp.int32), observation.customer_nodes])


def sample_slot(key: jax.Array, logits: jax.Array) -> jax.Array:
    """[] int32: a slot drawn from softmax(logits) by inverting the CDF with one uniform
    (cheaper on CPU than `jax.random.categorical`, which draws one Gumbel per slot).
    Masked slots (`finfo.min`) have probability exactly 0 and are never drawn.
    Consumes `key`."""
    probs = jax.nn.softmax(logits)
    cdf = jnp.cumsum(probs)
    u = jax.random.uniform(key, dtype=cdf.dtype) * cdf[-1]
    return jnp.argmax(cdf > u).astype(jnp.int32)


def greedy_slot(logits: jax.Array) -> jax.Array:
    """[] int32: the most likely slot (ties: the lowest slot)."""
    return jnp.argmax(logits).astype(jnp.int32)


@dataclasses.dataclass(frozen=True)
class ModelPolicy:
    """A `jaxvrp.env.rollout` policy driven by a `PolicyModel`.

    `view="po"` reads `timestep.observation` only (the PO policy); `view="fo"` reads
    `env.observe_nodes(state)` (the FO expert: the FO view in node order, no sort).
    `greedy` takes the argmax instead of a sample. `info` per decision: `log_prob` []
    of the chosen slot, `slot` [], `value` [], and with `record_logits` the `logits`
    [1+K2] and their `nodes` [1+K2] (the slot-to-node map) that training needs. Its
    carry is the per-episode cache: start a rollout with `carry=policy.init_carry(state)`.
    """

    model: PolicyModel
    params: Params
    view: str = "po"
    greedy: bool = False
    record_logits: bool = True

    def __post_init__(self):
        if self.view not in ("po", "fo"):
            raise ValueError(f"ModelPolicy.view must be 'po' or 'fo'; got {self.view!r}")

    def init_carry(self, state: State) -> EpisodeCache | None:
        """The per-episode caches of a batch of states [B]."""
        return jax.vmap(self.model.init_cache, in_axes=(None, 0))(self.params, state.instance)

    def observation(self, state: State, timestep: TimeStep) -> Observation:
        if self.view == "po":
            return timestep.observation
        return VRPTW(self.model.env_config).observe_nodes(state)

    def __call__(self, key: jax.Array, state: State, timestep: TimeStep, carry: Any):
        with jax.named_scope("observation"):
            obs = self.observation(state, timestep)
        with jax.named_scope("forward"):
            logits, value = self.model.apply_cached(self.params, carry, obs)
        with jax.named_scope("sample"):
            slot = greedy_slot(logits) if self.greedy else sample_slot(key, logits)
        info = {
            "log_prob": jax.nn.log_softmax(logits)[slot],
            "slot": slot,
            "value": value,
        }
        if self.record_logits:
            info["logits"] = logits
            info["nodes"] = slot_nodes(obs)
        return slot_nodes(obs)[slot], info, carry


def make_sampling_policy(model: PolicyModel, params: Params, view: str = "po", **kw) -> ModelPolicy:
    """A rollout policy that samples from the model's distribution."""
    return ModelPolicy(model, params, view=view, greedy=False, **kw)


def make_greedy_policy(model: PolicyModel, params: Params, view: str = "po", **kw) -> ModelPolicy:
    """A rollout policy that takes the model's most likely action."""
    return ModelPolicy(model, params, view=view, greedy=True, **kw)
