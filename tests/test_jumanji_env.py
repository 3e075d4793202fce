"""The Jumanji adapter (`jaxvrp.jumanji_env`), with Jumanji's own spec checks and
wrappers; skipped without the `jumanji` extra."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("jumanji")
from jumanji.testing.env_not_smoke import (
    check_env_does_not_smoke,
    check_env_specs_does_not_smoke,
)
from jumanji.wrappers import AutoResetWrapper, VmapWrapper

from jaxvrp import EnvConfig, make_earliest_due_feasible, rollout
from jaxvrp.jumanji_env import JumanjiVRPTW

CONFIG = EnvConfig(num_customers=8, num_vehicles=3, dynamic_ratio=0.3, max_k2=5)


def test_jumanjis_own_checks_pass():
    env = JumanjiVRPTW(CONFIG, k1=2, k2=4)
    check_env_specs_does_not_smoke(env)
    check_env_does_not_smoke(env)  # random slots, invalid ones included, to the end
    with pytest.raises(ValueError, match="k2"):
        JumanjiVRPTW(CONFIG, k1=2, k2=6)


def test_an_episode_through_jumanji_equals_jaxvrps_rollout():
    """The earliest-due rule played through the adapter (slots) scores what jaxvrp's own
    rollout of it (nodes) scores on the same instance."""
    env = JumanjiVRPTW(CONFIG, k1=2, k2=4)
    rule = make_earliest_due_feasible(CONFIG)
    key = jax.random.key(3)

    def slot_of(obs):  # the rule's node, back to its slot
        node = rule(None, None, type("T", (), {"observation": obs})(), None)[0]
        return jnp.where(node == 0, 0, jnp.argmax(obs.customer_nodes == node) + 1)

    @jax.jit
    def play(key):
        state, ts = env.reset(key)

        def body(carry, _):
            state, ts, total = carry
            state2, ts2 = env.step(state, slot_of(ts.observation))
            live = ~ts.last()
            return (state2, ts2, total + jnp.where(live, ts2.reward, 0.0)), None

        (state, ts, total), _ = jax.lax.scan(body, (state, ts, 0.0), None, CONFIG.max_steps)
        return total, state.env_state.total_reward

    total, env_total = play(key)
    _, sub = jax.random.split(key)
    s, t = env.env.reset(sub, 2, 4)
    s, t = jax.tree.map(lambda x: x[None], (s, t))
    final = jax.jit(lambda s, t: rollout(env.env, rule, jax.random.key(0), s, t))(s, t)[0]
    assert float(total) + float(t.reward[0]) == pytest.approx(float(final.total_reward[0]))
    assert float(env_total) == pytest.approx(float(final.total_reward[0]))


def test_auto_reset_and_vmap_wrappers_drive_it():
    env = VmapWrapper(AutoResetWrapper(JumanjiVRPTW(CONFIG, k1=2, k2=4)))
    keys = jax.random.split(jax.random.key(0), 4)

    @jax.jit
    def run(keys):
        state, ts = env.reset(keys)

        def body(carry, _):
            state, ts = carry
            state, ts = env.step(state, jnp.zeros((4,), jnp.int32))  # the depot: episodes end
            return (state, ts), (ts.step_type, ts.reward)

        return jax.lax.scan(body, (state, ts), None, 3 * CONFIG.max_steps)[1]

    step_type, reward = jax.device_get(run(keys))
    assert step_type.shape == (3 * CONFIG.max_steps, 4) and np.isfinite(reward).all()
    # every instance's episode ended (LAST = 2) and the wrapper started the next
    assert ((step_type == 2).sum(axis=0) >= 2).all()
