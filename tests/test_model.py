"""The policy model and its networks (`jaxvrp.policy.model`, `jaxvrp.policy.networks`;
SPEC sections 4 and 7): contract, masks, leaks, equivariance, the cached and batched
paths, rollout policies."""

from __future__ import annotations

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvrp import (
    PENDING,
    SERVED,
    VRPTW,
    EnvConfig,
    ModelConfig,
    PolicyModel,
    batch_reset,
    make_greedy_policy,
    make_nearest_feasible,
    make_policy,
    make_sampling_policy,
    rollout,
)
from jaxvrp.policy.masks import action_mask
from jaxvrp.policy.model import sample_slot, slot_nodes

# One xdist worker runs this module (pyproject: --dist loadgroup): its module fixtures and
# cached programs are built once, not once per worker.
pytestmark = pytest.mark.xdist_group("model")

ENV = EnvConfig(num_customers=12, num_vehicles=4, max_k1=2, max_k2=6, dynamic_ratio=0.5)


K1, K2 = 2, 4  # the PO view used below: fewer than the buffers, so some slots are padding


FMIN = jnp.finfo(jnp.float32).min


# Both variants with the shared trunk; the separate critic trunk has its own test below.
CASES = [("fast", True), ("transformer", True)]


@pytest.fixture(scope="module", params=CASES, ids=[f"{v}-share{s}" for v, s in CASES])
def model_params(request):
    variant, share = request.param
    model = PolicyModel.create(ModelConfig.small(variant=variant, share_value=share), ENV)
    return model, jax.jit(model.init)(jax.random.key(0))


@pytest.fixture(scope="module", params=["fast", "transformer"])
def shared_model(request):
    """One model per variant (shared trunk), for the tests that compile rollouts."""
    model = PolicyModel.create(ModelConfig.small(variant=request.param), ENV)
    return model, jax.jit(model.init)(jax.random.key(0))


def allowed(model: PolicyModel, obs) -> jax.Array:
    """[1+K2] bool: the slots the model may choose (the depot guard applied)."""
    return action_mask(obs, model.env_config.mean_speed, model.model_config.depot_guard)


@functools.cache
def _env_fns(config: EnvConfig):
    """`reset`, `observe` (k1, k2 static) and `observe_full` of VRPTW(config), jitted
    (one program each, not op by op)."""
    env = VRPTW(config)
    static = dict(static_argnums=(1, 2))
    return jax.jit(env.reset, **static), jax.jit(env.observe, **static), jax.jit(env.observe_full)


def reset(env: VRPTW, seed: int, k1: int = K1, k2: int = K2):
    return _env_fns(env.config)[0](jax.random.key(seed), k1, k2)


def observe(env: VRPTW, state, k1: int, k2: int):
    return _env_fns(env.config)[1](state, k1, k2)


def observe_full(env: VRPTW, state):
    return _env_fns(env.config)[2](state)


@functools.cache
def _episode_fns(config: EnvConfig):
    env = VRPTW(config)
    policy = make_nearest_feasible(config)

    def advance(state, ts, steps):
        def body(carry, _):
            node, _, _ = policy(None, *carry, None)
            return env.step(carry[0], node), None

        return jax.lax.scan(body, (state, ts), None, length=steps)[0]

    return _env_fns(config)[0], jax.jit(advance, static_argnums=2)


def mid_episode(env: VRPTW, seed: int, k1: int = K1, k2: int = K2, steps: int = 6):
    """A state some decisions into an episode (vehicles spread out, customers served)."""
    reset, advance = _episode_fns(env.config)
    state, ts = reset(jax.random.key(seed), k1, k2)
    return advance(state, ts, steps)


def model_rollout(env, policy, seed, states, timesteps, **record):
    """The jitted `rollout` of a model policy from a batch, its cache as the carry."""

    def run(s, t):
        return rollout(env, policy, jax.random.key(seed), s, t, policy.init_carry(s), **record)

    return jax.jit(run)(states, timesteps)[2]


@functools.cache
def jitted(model):
    return jax.jit(model.apply), jax.jit(model.init_cache), jax.jit(model.apply_cached)


def both_paths(model, params, state, obs):
    """(logits, value) from `apply` and from `apply_cached` with a cache of `state`."""
    apply, init_cache, apply_cached = jitted(model)
    cache = init_cache(params, state.instance)
    return apply(params, obs), apply_cached(params, cache, obs)


@functools.cache
def training_paths(model):
    """The training passes over episodes [B, T], jitted: `apply_batch`, and
    `apply_batch` with a critic view (stage 2 in one pass). (`apply_episode` runs the
    same per-episode decode as `apply_batch`, without the groups and chunks.)"""

    def pair(params, instances, observations, critic_observations):
        return model.apply_batch(
            params, instances, observations, critic_observations=critic_observations
        )

    return jax.jit(model.apply_batch), jax.jit(pair)


def stacked(trees):
    """A list of B pytrees as one [B, ...] (stacked in NumPy: one op, not B)."""
    return jax.tree.map(lambda *xs: jnp.asarray(np.stack(xs)), *trees)


@functools.cache
def batched_full_view(config: EnvConfig):
    """Jitted `observe_full` of a batch of states [B]."""
    return jax.jit(jax.vmap(VRPTW(config).observe_full))


def repeated(tree, steps, axis=0):
    """`tree` with a new axis of `steps` copies at `axis`."""
    return jax.tree.map(lambda x: jnp.repeat(jnp.expand_dims(x, axis), steps, axis), tree)


@functools.cache
def loss_and_grad(model):
    """Jitted value_and_grad of a loss over both paths (`apply`, `apply_cached`): the
    log-probs of the valid slots, an entropy over all slots and the value squared; its
    aux output is both paths' (logits, value)."""

    def loss(p, st, obs):
        cache = model.init_cache(p, st.instance)
        outs = (model.apply(p, obs), model.apply_cached(p, cache, obs))
        mask = allowed(model, obs)
        total = 0.0
        for logits, value in outs:
            logp = jax.nn.log_softmax(logits)
            probs = jnp.exp(logp)
            entropy = -jnp.sum(jnp.where(mask, probs * logp, 0.0))
            total += jnp.sum(jnp.where(mask, logp, 0.0)) + entropy + value**2
        return total, outs

    return jax.jit(jax.value_and_grad(loss, has_aux=True))


def test_make_policy_contract():
    params, apply = make_policy(ModelConfig.small(), ENV, jax.random.key(1))
    assert isinstance(params, dict)
    assert all(isinstance(x, jax.Array) for x in jax.tree.leaves(params))
    env = VRPTW(ENV)
    _, ts = reset(env, 2)
    logits, value = jax.jit(apply)(params, ts.observation)
    chex.assert_shape(logits, (1 + ENV.K2,))
    chex.assert_shape(value, ())
    assert logits.dtype == jnp.float32 and value.dtype == jnp.float32
    # At t = 0 every vehicle is at the depot with reachable customers in view: the
    # depot guard refuses the depot there; the rest of the mask is the observation's.
    expected = ts.observation.action_mask.at[0].set(False)
    np.testing.assert_array_equal(logits == FMIN, ~expected)


@pytest.mark.parametrize("jit", [False, True])
def test_shapes_single_and_batch_512(shared_model, jit):
    model, params = shared_model
    env = VRPTW(ENV)
    state, ts = reset(env, 3)
    apply = jax.jit(model.apply) if jit else model.apply
    logits, value = apply(params, ts.observation)
    chex.assert_shape(logits, (1 + ENV.K2,))
    chex.assert_shape(value, ())
    logits_fo, _ = apply(params, observe_full(env, state))
    chex.assert_shape(logits_fo, (1 + ENV.num_customers,))
    if not jit:
        return  # batch 512 compiled only: op-by-op it takes long and proves nothing more
    states, tss = batch_reset(env, jax.random.key(4), 512, K1, K2)
    logits, value = jax.jit(jax.vmap(model.apply, in_axes=(None, 0)))(params, tss.observation)
    chex.assert_shape(logits, (512, 1 + ENV.K2))
    chex.assert_shape(value, (512,))
    chex.assert_tree_all_finite(value)
    caches = jax.vmap(model.init_cache, in_axes=(None, 0))(params, states.instance)
    cached = jax.jit(jax.vmap(model.apply_cached, in_axes=(None, 0, 0)))
    logits_c, value_c = cached(params, caches, tss.observation)
    chex.assert_shape(logits_c, (512, 1 + ENV.K2))
    chex.assert_shape(value_c, (512,))


def test_jit_equals_no_jit(model_params):
    model, params = model_params
    env = VRPTW(ENV)
    state, ts = mid_episode(env, 5)
    cache = model.init_cache(params, state.instance)
    eager = model.apply(params, ts.observation)
    jitted = jax.jit(model.apply)(params, ts.observation)
    chex.assert_trees_all_close(eager, jitted, rtol=1e-5, atol=1e-5)
    eager = model.apply_cached(params, cache, ts.observation)
    jitted = jax.jit(model.apply_cached)(
        params, jax.jit(model.init_cache)(params, state.instance), ts.observation
    )
    chex.assert_trees_all_close(eager, jitted, rtol=1e-5, atol=1e-5)


def test_apply_traces_once(model_params):
    model, params = model_params
    env = VRPTW(ENV)
    _, ts1 = reset(env, 6)
    _, ts2 = reset(env, 7)
    chex.clear_trace_counter()
    apply = jax.jit(chex.assert_max_traces(model.apply, n=1))
    apply(params, ts1.observation)
    apply(params, ts2.observation)


def test_params_survive_the_librarys_checkpoint_files(model_params, tmp_path):
    """Parameters saved and restored the way training does (orbax, `jaxvrp.train.
    checkpoint`) give the same policy."""
    from jaxvrp.train import TrainConfig
    from jaxvrp.train import checkpoint as ckpt
    from jaxvrp.train.stages import Stage

    model, params = model_params
    env = VRPTW(ENV)
    _, ts = reset(env, 8)
    apply = jitted(model)[0]
    ref = apply(params, ts.observation)
    stage = Stage.create(TrainConfig(model=model.model_config, env=ENV, batch_size=2))
    state = jax.jit(stage.init)(jax.random.key(3), params)
    ckpt.save_checkpoint(tmp_path, state)
    restored = ckpt.restore_checkpoint(tmp_path, jax.eval_shape(lambda: state))
    chex.assert_trees_all_equal(restored, state)
    chex.assert_trees_all_equal(apply(restored.params, ts.observation), ref)


def test_masked_slots_get_zero_probability_and_clipped_logits(model_params):
    model, params = model_params
    env = VRPTW(ENV)
    state, ts = mid_episode(env, 9)
    obs = ts.observation
    assert not bool(jnp.all(obs.action_mask))  # some padding slots to check
    for logits, _ in both_paths(model, params, state, obs):
        probs = jax.nn.softmax(logits)
        assert bool(jnp.all(probs[~obs.action_mask] == 0.0))
        np.testing.assert_allclose(float(jnp.sum(probs)), 1.0, rtol=1e-6)
        valid = logits[obs.action_mask]
        assert bool(jnp.all(jnp.abs(valid) <= model.model_config.clip))


def _only_depot_state(env: VRPTW, seed: int):
    state, _ = reset(env, seed)
    state = state.replace(status=jnp.full_like(state.status, SERVED))
    return state, observe(env, state, K1, K2)


def test_gradients_finite_under_masks_and_when_only_the_depot_is_valid(model_params):
    """Finite logits, value and gradients (both paths) with padding slots, with only the
    depot valid, with an empty vehicle buffer (k1 = 0) and with a fully masked action
    row (not an observation `step` makes: the depot is always valid)."""
    model, params = model_params
    env = VRPTW(ENV)
    state, ts = mid_episode(env, 10)
    depot_state, depot_obs = _only_depot_state(env, 11)
    assert bool(depot_obs.action_mask[0]) and not bool(jnp.any(depot_obs.action_mask[1:]))
    no_vehicles = observe(env, state, 0, K2)
    alone = observe(env, depot_state, 0, K2)  # nothing but the depot to attend to
    assert not bool(jnp.any(no_vehicles.vehicle_mask)) and bool(jnp.any(no_vehicles.customer_mask))
    assert not bool(jnp.any(alone.vehicle_mask) or jnp.any(alone.customer_mask))
    masked = alone.replace(action_mask=jnp.zeros_like(alone.action_mask))
    cases = [(state, ts.observation), (depot_state, depot_obs), (state, no_vehicles)]
    cases += [(depot_state, alone), (depot_state, masked)]
    grad_fn = loss_and_grad(model)
    for st, obs in cases:
        (value, outs), grads = grad_fn(params, st, obs)
        chex.assert_tree_all_finite((value, outs, grads))
        norm = sum(float(jnp.sum(g**2)) for g in jax.tree.leaves(grads))
        assert norm > 0
    for logits, value in both_paths(model, params, depot_state, depot_obs):
        chex.assert_tree_all_finite((logits, value))
        np.testing.assert_array_equal(jax.nn.softmax(logits), jnp.eye(1 + ENV.K2)[0])
    for logits, value in both_paths(model, params, depot_state, masked):
        np.testing.assert_array_equal(logits, jnp.full_like(logits, FMIN))
        chex.assert_tree_all_finite((jax.nn.log_softmax(logits), value))


def test_single_vehicle_env_stays_finite(shared_model):
    """M = 1: the vehicle buffer has no slot at all (K1 = 0). `apply`, `apply_cached` and
    the training pass (4 decisions, with gradients) give finite logits and values that
    agree (with the parameters of the ENV model: no weight depends on N, M, K1, K2)."""
    model, params = shared_model
    config = dataclasses.replace(ENV, num_vehicles=1, max_k1=None)
    solo = PolicyModel(model.model_config, config)
    env = VRPTW(config)
    state, _ = mid_episode(VRPTW(ENV), 40)  # its instance, with vehicle 0's speeds only
    inst = state.instance.replace(speed=state.instance.speed[:1])
    state, ts = jax.jit(env.init, static_argnums=(1, 2))(inst, 0, K2)  # eager: slower
    obs = ts.observation
    chex.assert_shape(obs.vehicle_features, (0, 5))
    episode_obs = repeated(obs, 4)  # [4, ...]: an episode of 4 decisions

    def training_loss(p):
        logits, values = solo.apply_episode(p, inst, episode_obs)
        logp = jnp.where(allowed(solo, obs), jax.nn.log_softmax(logits), 0.0)
        return jnp.sum(logp) + jnp.sum(values**2), (logits, values)

    def run(p):
        cache = solo.init_cache(p, inst)
        paths = (solo.apply(p, obs), solo.apply_cached(p, cache, obs))
        return paths, jax.value_and_grad(training_loss, has_aux=True)(p)

    paths, ((value, episode), grads) = jax.jit(run)(params)
    chex.assert_tree_all_finite((paths, value, episode, grads))
    assert sum(float(jnp.sum(g**2)) for g in jax.tree.leaves(grads)) > 0
    (la, va), (lc, vc) = paths
    np.testing.assert_array_equal(la == FMIN, ~allowed(solo, obs))
    assert bool(jnp.any(obs.action_mask[1:]))  # customers to score, not just the depot
    for logits, value in [(lc, vc), (episode[0][0], episode[1][0])]:
        np.testing.assert_allclose(logits, la, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(value, va, rtol=1e-5, atol=1e-5)


def test_padding_slot_contents_do_not_change_the_output(model_params):
    """Masked equals sliced, part 1: garbage in unfilled slots is invisible."""
    model, params = model_params
    env = VRPTW(ENV)
    state, _ = mid_episode(env, 12)
    obs = observe(env, state, 1, K2)  # one of two vehicle slots filled
    assert not bool(jnp.all(obs.customer_mask)) and not bool(jnp.all(obs.vehicle_mask))
    noise = jax.random.uniform(
        jax.random.key(13), obs.customer_features.shape, minval=-50, maxval=50
    )
    vnoise = jax.random.uniform(jax.random.key(14), obs.vehicle_features.shape, minval=-9, maxval=9)
    junk = obs.replace(
        customer_features=jnp.where(obs.customer_mask[:, None], obs.customer_features, noise),
        customer_nodes=jnp.where(obs.customer_mask, obs.customer_nodes, 7),
        vehicle_features=jnp.where(obs.vehicle_mask[:, None], obs.vehicle_features, vnoise),
        vehicle_ids=jnp.where(obs.vehicle_mask, obs.vehicle_ids, 3),
    )
    clean = both_paths(model, params, state, obs)
    dirty = both_paths(model, params, state, junk)
    chex.assert_trees_all_equal(clean, dirty)
    # Not even NaN or inf (0 * NaN would be NaN): empty slots are zeroed before any layer.
    bad = jnp.asarray([jnp.nan, jnp.inf, -jnp.inf])
    nonfinite = junk.replace(
        customer_features=jnp.where(
            obs.customer_mask[:, None], obs.customer_features, jnp.resize(bad, (8,))
        ),
        vehicle_features=jnp.where(
            obs.vehicle_mask[:, None], obs.vehicle_features, jnp.resize(bad[::-1], (5,))
        ),
    )
    chex.assert_trees_all_equal(both_paths(model, params, state, nonfinite), clean)


def test_padding_slots_equal_a_sliced_buffer(model_params):
    """Masked equals sliced, part 2: buffers of exactly (k1, k2) slots give the same
    logits on the filled slots and the same value."""
    model, params = model_params
    env = VRPTW(ENV)
    state, ts = mid_episode(env, 15)
    k1, k2 = int(state.k1), int(state.k2)
    filled = int(jnp.sum(ts.observation.customer_mask))
    small_env = VRPTW(EnvConfig(**{**ENV.__dict__, "max_k1": k1, "max_k2": k2}))
    small_obs = observe(small_env, state, k1, k2)
    assert small_obs.customer_mask.shape == (k2,)
    big = both_paths(model, params, state, ts.observation)
    small = both_paths(model, params, state, small_obs)
    for (lb, vb), (ls, vs) in zip(big, small, strict=True):
        np.testing.assert_allclose(ls[: 1 + filled], lb[: 1 + filled], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(vs, vb, rtol=1e-5, atol=1e-5)


def _unobserved_pending(state, obs):
    observed = set(np.asarray(obs.customer_nodes[obs.customer_mask]).tolist())
    pending = np.flatnonzero(np.asarray(state.status) == PENDING) + 1
    return [int(j) for j in pending if j not in observed]


def _assert_same_view(env, a, b):
    """Precondition of a leak test: the change is outside the acting vehicle's view."""
    chex.assert_trees_all_equal(
        observe(env, a, int(a.k1), int(a.k2)), observe(env, b, int(b.k1), int(b.k2))
    )


def _changed_customer(state, j, **fields):
    inst = state.instance
    i = j - 1
    updates = {name: getattr(inst, name).at[i].set(v) for name, v in fields.items()}
    return state.replace(instance=inst.replace(**updates))


def test_unobserved_customers_and_vehicles_leave_po_logits_bit_identical(model_params):
    model, params = model_params
    env = VRPTW(ENV)
    checked = 0
    pairs = []  # ((state, view), (changed state, its view)) for the training path below
    for seed in range(16, 24):
        state, ts = mid_episode(env, seed)
        if bool(state.done):
            continue
        obs = ts.observation
        ref = both_paths(model, params, state, obs)
        variants = []
        hidden = [int(j) + 1 for j in np.flatnonzero(np.asarray(state.status) == 0)]
        for j in _unobserved_pending(state, obs)[:2] + hidden[:1]:
            inst = state.instance
            pos = node_xy = inst.customer_xy[j - 1]
            here = observe_full(env, state).self_features[:2]
            far = jnp.clip(here + 2.0 * (node_xy - here), 0, ENV.grid_size)  # farther away
            variants += [
                _changed_customer(state, j, customer_xy=far),
                _changed_customer(state, j, ready=0.0, due=ENV.horizon),
                _changed_customer(state, j, service=29.0, price=5.0, has_tw=False),
                _changed_customer(state, j, reveal=3.0),
                state.replace(status=state.status.at[j - 1].set(SERVED)),
            ]
            del pos
        seen = {int(v) for v in np.asarray(obs.vehicle_ids[obs.vehicle_mask])}
        for v in range(ENV.num_vehicles):
            if v == int(state.vehicle) or v in seen:
                continue
            variants += [
                state.replace(vehicle_avail=state.vehicle_avail.at[v].add(17.0)),
                state.replace(vehicle_done=state.vehicle_done.at[v].set(True)),
            ]
        for changed in variants:
            _assert_same_view(env, state, changed)
            # The cache is rebuilt from the changed instance: it holds the change.
            view = observe(env, changed, K1, K2)
            out = both_paths(model, params, changed, view)
            chex.assert_trees_all_equal(out, ref)
            pairs.append(((state, obs), (changed, view)))
            checked += 1
    assert checked >= 20

    # The training path, with its own kernels (matrix products over the decisions of an
    # episode), on the same changes: episodes of 4 decisions. Stage 2's one pass also
    # takes each state's FO view for the critic, which does see the change: the PO
    # logits must not (with a shared trunk both views share the trunk's products).
    def inputs(states_and_views):
        states, views = (stacked(x) for x in zip(*states_and_views, strict=True))
        fo = batched_full_view(ENV)(states)
        return states.instance, repeated(views, 4, axis=1), repeated(fo, 4, axis=1)

    ref, out = (inputs(x) for x in zip(*pairs, strict=True))
    batch, pair = training_paths(model)
    chex.assert_trees_all_equal(batch(params, *out[:2]), batch(params, *ref[:2]))
    chex.assert_trees_all_equal(pair(params, *out)[0], pair(params, *ref)[0])


def test_observed_customers_and_vehicles_change_the_logits(model_params):
    model, params = model_params
    env = VRPTW(ENV)
    state, ts = mid_episode(env, 25)
    obs = ts.observation
    assert bool(obs.customer_mask[0]) and bool(obs.vehicle_mask[0])
    ref = both_paths(model, params, state, obs)
    j = int(obs.customer_nodes[0])
    v = int(obs.vehicle_ids[0])
    due = float(state.instance.due[j - 1])
    for changed in [
        _changed_customer(state, j, due=due + 40.0),
        _changed_customer(state, j, service=float(state.instance.service[j - 1]) + 7.0),
        state.replace(vehicle_avail=state.vehicle_avail.at[v].add(60.0)),
    ]:
        out = both_paths(model, params, changed, observe(env, changed, K1, K2))
        for (l_ref, _), (l_new, _) in zip(ref, out, strict=True):
            assert not bool(jnp.all(l_ref == l_new))


def test_permuting_observed_customers_permutes_the_logits(model_params):
    model, params = model_params
    env = VRPTW(ENV)
    state, ts = mid_episode(env, 26)
    obs = ts.observation
    filled = int(jnp.sum(obs.customer_mask))
    assert filled >= 3
    perm = np.arange(ENV.K2)
    perm[:filled] = np.random.default_rng(0).permutation(filled)
    shuffled = obs.replace(
        customer_features=obs.customer_features[perm],
        customer_nodes=obs.customer_nodes[perm],
        customer_mask=obs.customer_mask[perm],
        action_mask=obs.action_mask[np.concatenate([[0], perm + 1])],
    )
    vperm = np.arange(ENV.K1)[::-1].copy() if int(jnp.sum(obs.vehicle_mask)) == ENV.K1 else None
    if vperm is not None:
        shuffled = shuffled.replace(
            vehicle_features=obs.vehicle_features[vperm],
            vehicle_ids=obs.vehicle_ids[vperm],
            vehicle_mask=obs.vehicle_mask[vperm],
        )
    for (lo, vo), (ls, vs) in zip(
        both_paths(model, params, state, obs),
        both_paths(model, params, state, shuffled),
        strict=True,
    ):
        slot_perm = np.concatenate([[0], perm + 1])
        np.testing.assert_allclose(ls, lo[slot_perm], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(vs, vo, rtol=1e-5, atol=1e-5)


def test_cached_and_episode_paths_equal_apply(model_params):
    model, params = model_params
    env = VRPTW(ENV)
    state, ts = mid_episode(env, 27)
    _, later = mid_episode(env, 27, steps=9)
    episode = jax.jit(model.apply_episode)
    for obs, other in [(ts.observation, later.observation), (observe_full(env, state), None)]:
        (la, va), (lc, vc) = both_paths(model, params, state, obs)
        np.testing.assert_allclose(lc, la, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(vc, va, rtol=1e-5, atol=1e-5)
        # the episode path: T observations of one episode in one call
        other = obs if other is None else other
        stacked = jax.tree.map(lambda a, b: jnp.stack([a, b]), obs, other)
        le, ve = episode(params, state.instance, stacked)
        lb, vb = jitted(model)[0](params, other)
        np.testing.assert_allclose(le, np.stack([la, lb]), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(ve, np.stack([va, vb]), rtol=1e-5, atol=1e-5)


def test_cached_slot_path_above_the_unroll_bound_equals_apply(shared_model, monkeypatch):
    """A PO decision reads its K2 gathered cache rows with unrolled multiply-adds up to
    `UNROLL_CANDIDATES` slots and with a matrix product above: both equal `apply`."""
    from jaxvrp.policy import fast as networks

    model, params = shared_model
    if model.model_config.variant != "fast":
        pytest.skip("only `fast` caches rows")
    env = VRPTW(ENV)
    state, ts = mid_episode(env, 29)
    expected = model.apply(params, ts.observation)
    cache = model.init_cache(params, state.instance)
    for bound in (networks.UNROLL_CANDIDATES, 2):  # K2 = 6 slots: below, then above
        monkeypatch.setattr(networks, "UNROLL_CANDIDATES", bound)
        chex.assert_trees_all_close(
            model.apply_cached(params, cache, ts.observation), expected, rtol=1e-5, atol=1e-5
        )


def test_episode_and_batch_paths_equal_apply_and_skip_ended_chunks(shared_model):
    model, params = shared_model
    env = VRPTW(ENV)
    states, tss = batch_reset(env, jax.random.key(28), 4, K1, K2)
    pol = make_greedy_policy(model, params)
    traj = model_rollout(
        env, pol, 0, states, tss, record_observations=True, record_full_observations=True,
        record_states=True,
    )  # fmt: skip
    obs, full, live = traj.observation, traj.full_observation, traj.valid  # [B, T, ...]
    # The recorded states (instance left out) are the states the decisions were made in.
    assert traj.state.instance is None
    np.testing.assert_array_equal(traj.state.time, traj.time)
    np.testing.assert_array_equal(traj.state.vehicle, traj.vehicle)
    # Each path is its own program, summing in its own order: float32 agreement to 1e-4
    # (seen 8e-5 relative with the suite's XLA optimisation level 0, conftest).
    per_step_fn = jax.jit(jax.vmap(jax.vmap(model.apply, in_axes=(None, 0)), in_axes=(None, 0)))
    per_step, per_step_full = per_step_fn(params, obs), per_step_fn(params, full)
    episode = jax.jit(jax.vmap(model.apply_episode, in_axes=(None, 0, 0)))(
        params, states.instance, obs
    )
    chex.assert_trees_all_close(episode, per_step, rtol=1e-4, atol=5e-5)

    # Two groups of 2 episodes, sorted by length: each group runs its chunks up to its
    # own longest episode; the outputs of the steps it skipped are 0.
    chunk = 4
    batch = jax.jit(model.apply_batch, static_argnames=("chunk", "group"))
    logits, values = batch(params, states.instance, obs, live, chunk=chunk, group=2)
    lengths = np.asarray(jnp.sum(live, axis=1))
    order = np.argsort(-lengths, kind="stable")
    ran = np.zeros(live.shape, bool)
    for members in (order[:2], order[2:]):
        ran[members, : -(-lengths[members].max() // chunk) * chunk] = True
    assert not ran.all() and not ran[order[2:]].any(axis=0).all()  # groups skipped steps
    assert bool(jnp.all(logits[~ran] == 0)) and bool(jnp.all(values[~ran] == 0))
    np.testing.assert_allclose(logits[ran], per_step[0][ran], rtol=1e-4, atol=5e-5)
    np.testing.assert_allclose(values[ran], per_step[1][ran], rtol=1e-4, atol=5e-5)

    # Stage 2 in one pass: the logits of the PO view, the values of the FO view, the
    # latter rebuilt from the recorded states (in node order: the same values as the
    # sorted observe_full's, to float rounding).
    def pair(p):
        return model.apply_batch(p, states.instance, obs, live, critic_observations=traj.state)

    def loss(p):  # its gradient (below), and its outputs, from one program
        logits, values = pair(p)
        logp = jnp.take_along_axis(jax.nn.log_softmax(logits), traj.info["slot"][..., None], -1)
        return jnp.sum(jnp.where(live, values - logp[..., 0], 0.0)), (logits, values)

    (_, (logits, values)), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(params)
    live_np = np.asarray(live)
    np.testing.assert_allclose(logits[live_np], per_step[0][live_np], rtol=1e-4, atol=5e-5)
    np.testing.assert_allclose(values[live_np], per_step_full[1][live_np], rtol=1e-4, atol=5e-5)
    # Stage 1's pass on the states: logits over nodes (slot j = node j), the FO view's
    # logits moved from its slots onto their nodes.
    node_logits, node_values = jax.jit(model.apply_batch)(params, states.instance, traj.state, live)
    chex.assert_shape(node_logits, (*live.shape, 1 + ENV.num_customers))
    nodes = np.concatenate([np.zeros((*live.shape, 1), int), np.asarray(full.customer_nodes)], -1)
    moved = np.take_along_axis(np.asarray(node_logits), nodes, axis=-1)
    filled = np.asarray(full.action_mask)
    np.testing.assert_allclose(
        moved[live_np][filled[live_np]], per_step_full[0][live_np][filled[live_np]],
        rtol=1e-4, atol=5e-5,
    )  # fmt: skip
    np.testing.assert_allclose(
        node_values[live_np], per_step_full[1][live_np], rtol=1e-4, atol=5e-5
    )
    # MACOPO's teacher pass: those logits at the PO slots' nodes and their logsumexp,
    # gathered inside the pass.
    po_nodes = np.concatenate([np.zeros((*live.shape, 1), int), np.asarray(obs.customer_nodes)], -1)
    at, log_all = jax.jit(model.logits_at_nodes)(params, states.instance, traj.state,
                                                  jnp.asarray(po_nodes), live)  # fmt: skip
    expected = np.take_along_axis(np.asarray(node_logits), po_nodes, axis=-1)
    np.testing.assert_allclose(at[live_np], expected[live_np], rtol=1e-5, atol=1e-5)
    lse = jax.nn.logsumexp(node_logits, axis=-1)
    np.testing.assert_allclose(log_all[live_np], lse[live_np], rtol=1e-5, atol=1e-5)

    chex.assert_tree_all_finite(grads)
    assert sum(float(jnp.sum(g**2)) for g in jax.tree.leaves(grads)) > 0


def test_unshared_critic_has_its_own_trunk():
    model = PolicyModel.create(ModelConfig.small(variant="fast", share_value=False), ENV)
    shared = PolicyModel.create(ModelConfig.small(variant="fast"), ENV)
    params, p_shared = jax.jit(lambda k: (model.init(k), shared.init(k)))(jax.random.key(29))
    assert set(params) == {"actor", "critic", "value_head"}
    assert set(p_shared) == {"actor", "value_head"}
    env = VRPTW(ENV)
    state, ts = mid_episode(env, 30)
    obs = jax.jit(env.observe_full)(state)
    # Stage 2 in one pass with the critic's own trunk: PO logits, the critic's FO value.
    instances = jax.tree.map(lambda x: x[None], state.instance)  # B = 1, T = 1
    po, fo = jax.tree.map(lambda x: x[None, None], (ts.observation, obs))

    @jax.jit
    def run(params, p_shared):  # one program: the gradients and both passes
        g_value = jax.grad(lambda p: model.apply(p, obs)[1])(params)
        g_logit = jax.grad(
            lambda p: jnp.sum(jnp.where(obs.action_mask, model.apply(p, obs)[0], 0))
        )(params)
        pair = model.apply_batch(params, instances, po, critic_observations=fo)
        applied = (model.apply(params, ts.observation)[0], model.apply(params, obs)[1])
        g_shared = jax.grad(lambda p: shared.apply(p, obs)[1])(p_shared)
        return g_value, g_logit, pair, applied, g_shared

    g_value, g_logit, (logits, values), (po_logits, fo_value), g_shared = run(params, p_shared)
    assert all(bool(jnp.all(g == 0)) for g in jax.tree.leaves(g_value["actor"]))
    assert all(bool(jnp.all(g == 0)) for g in jax.tree.leaves(g_logit["critic"]))
    np.testing.assert_allclose(logits[0, 0], po_logits, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(values[0, 0], fo_value, rtol=1e-5, atol=1e-5)
    assert any(bool(jnp.any(g != 0)) for g in jax.tree.leaves(g_shared["actor"]))


def test_greedy_rollout_takes_the_argmax_and_fo_view_sees_every_customer(shared_model):
    model, params = shared_model
    # The expert's actions are valid where the episode's k is the FO view (M-1, N).
    fo_env = EnvConfig(**{**ENV.__dict__, "max_k1": None, "max_k2": None})
    fo_model = PolicyModel.create(model.model_config, fo_env)
    for view, width in [("po", ENV.K2), ("fo", ENV.num_customers)]:
        m, cfg = (model, ENV) if view == "po" else (fo_model, fo_env)
        env = VRPTW(cfg)
        k1, k2 = (K1, K2) if view == "po" else (cfg.num_vehicles - 1, cfg.num_customers)
        states, tss = batch_reset(env, jax.random.key(31), 8, k1, k2)
        pol = make_greedy_policy(m, params, view=view)
        traj = model_rollout(env, pol, 0, states, tss)
        logits, slot = traj.info["logits"], traj.info["slot"]
        chex.assert_shape(logits, (8, cfg.max_steps, 1 + width))
        live = traj.valid
        np.testing.assert_array_equal(
            jnp.where(live, slot, 0), jnp.where(live, jnp.argmax(logits, -1), 0)
        )
        nodes = jnp.take_along_axis(traj.info["nodes"], slot[..., None], -1)[..., 0]
        np.testing.assert_array_equal(jnp.where(live, traj.action, 0), jnp.where(live, nodes, 0))
        assert not bool(jnp.any(traj.invalid_action))
        logp = jnp.take_along_axis(jax.nn.log_softmax(logits), slot[..., None], -1)[..., 0]
        np.testing.assert_allclose(  # info after the end is zeros: compare live steps
            jnp.where(live, traj.info["log_prob"], 0),
            jnp.where(live, logp, 0),
            rtol=1e-5,
            atol=1e-5,
        )


def test_sampling_rollout_takes_valid_actions_and_records_zeros_after_the_end(shared_model):
    model, params = shared_model
    env = VRPTW(ENV)
    states, tss = batch_reset(env, jax.random.key(32), 16, K1, K2)
    pol = make_sampling_policy(model, params)
    traj = model_rollout(env, pol, 1, states, tss)
    assert not bool(jnp.any(traj.invalid_action))
    # Episodes that ended while others went on record zeros, as after the batch's end.
    valid = np.asarray(traj.valid)
    assert (~valid & valid.any(axis=0)).any()
    for name, leaf in traj.info.items():
        assert not np.asarray(leaf)[~valid].any(), name
    assert (np.asarray(traj.info["logits"])[valid, 0] != 0).all()  # the depot's logit
    logp = jnp.take_along_axis(
        jax.nn.log_softmax(traj.info["logits"]), traj.info["slot"][..., None], -1
    )[..., 0]
    live = traj.valid
    np.testing.assert_allclose(
        jnp.where(live, traj.info["log_prob"], 0), jnp.where(live, logp, 0), rtol=1e-5, atol=1e-5
    )
    chex.assert_tree_all_finite(traj.info["log_prob"])


def test_sample_slot_follows_the_distribution_and_never_picks_masked_slots():
    mask = jnp.array([True, False, True, True, False, True])
    logits = jnp.where(mask, jnp.array([0.0, 3.0, 1.0, -1.0, 5.0, 0.5]), FMIN)
    keys = jax.random.split(jax.random.key(33), 20000)
    slots = np.asarray(jax.jit(jax.vmap(sample_slot, in_axes=(0, None)))(keys, logits))
    counts = np.bincount(slots, minlength=6) / len(slots)
    probs = np.asarray(jax.nn.softmax(logits))
    assert counts[1] == 0 and counts[4] == 0
    np.testing.assert_allclose(counts, probs, atol=0.015)
    only_depot = jnp.where(jnp.arange(6) == 0, 0.0, FMIN)
    assert set(np.asarray(jax.vmap(sample_slot, in_axes=(0, None))(keys[:500], only_depot))) == {0}


def test_slot_nodes_maps_slots_to_nodes():
    env = VRPTW(ENV)
    _, ts = reset(env, 34)
    nodes = slot_nodes(ts.observation)
    assert int(nodes[0]) == 0
    np.testing.assert_array_equal(nodes[1:], ts.observation.customer_nodes)
