"""Instances checked before they are played (`jaxvrp.env.validation`): each bad value
named by its field outside jit, and played to a bounded end inside it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY_CONFIG

from jaxvrp import VRPTW, random_policy, rollout, validate_instance

# (what is wrong, the edit of the tiny instance, the error naming the field)
BAD_VALUES = [
    ("zero speed", lambda i: i.replace(speed=i.speed.at[0, 2].set(0.0)),
     r"instance\.speed must be > 0 .*vehicle 0 towards node 2 has 0\.0"),
    ("negative speed", lambda i: i.replace(speed=i.speed.at[1, 0].set(-1.0)),
     r"instance\.speed must be > 0 .*vehicle 1 towards node 0"),
    ("NaN speed", lambda i: i.replace(speed=i.speed.at[1, 3].set(jnp.nan)),
     r"instance\.speed must be finite; vehicle 1 towards node 3 has nan"),
    ("NaN coordinate", lambda i: i.replace(customer_xy=i.customer_xy.at[1, 0].set(jnp.nan)),
     r"instance\.customer_xy must be finite; customer 2 has nan"),
    ("NaN depot", lambda i: i.replace(depot_xy=i.depot_xy.at[1].set(jnp.nan)),
     r"instance\.depot_xy must be finite; the depot has nan"),
    ("infinite ready time", lambda i: i.replace(ready=i.ready.at[0].set(jnp.inf)),
     r"instance\.ready must be finite; customer 1 has inf"),
    ("NaN service", lambda i: i.replace(service=i.service.at[2].set(jnp.nan)),
     r"instance\.service must be finite; customer 3"),
    ("negative service", lambda i: i.replace(service=i.service.at[0].set(-2.0)),
     r"instance\.service must be >= 0 .*customer 1 has -2\.0"),
    ("window past the horizon", lambda i: i.replace(due=i.due.at[3].set(150.0)),
     r"instance\.due must be <= the horizon 100\.0 .*customer 4 has 150\.0"),
]  # fmt: skip


@pytest.fixture(scope="module")
def episode_of():
    """A jitted episode of one instance of the tiny config, random actions: (final
    state, live decisions). Inside jit the instance's values are taken as given."""
    env = VRPTW(TINY_CONFIG)

    @jax.jit
    def play(instance):
        state, ts = env.init(instance, 1, 4)
        state, ts = jax.tree.map(lambda x: x[None], (state, ts))
        final, _, traj = rollout(env, random_policy, jax.random.key(0), state, ts)
        return jax.tree.map(lambda x: x[0], final), traj.valid.sum()

    return play


@pytest.mark.parametrize("what,edit,error", BAD_VALUES, ids=[b[0] for b in BAD_VALUES])
def test_validate_instance_names_the_field_and_jit_plays_it_to_a_bounded_end(
    tiny_env, tiny_instance, episode_of, what, edit, error
):
    validate_instance(TINY_CONFIG, tiny_instance)  # the good one passes
    bad = edit(tiny_instance)
    with pytest.raises(ValueError, match=error):
        validate_instance(TINY_CONFIG, bad)
    with pytest.raises(ValueError, match=error):
        tiny_env.init(bad, 1, 4)  # init outside jit validates
    # Inside jit nothing can be raised: the episode still ends, within max_steps, with a
    # finite total reward within rule 5's bounds [-n, n] (jaxvrp.env.validation).
    final, decisions = episode_of(bad)
    assert bool(final.done) and 0 < int(decisions) <= tiny_env.max_steps
    total = float(final.total_reward)
    assert np.isfinite(total) and -4 <= total <= 4, total


def test_validate_instance_needs_concrete_values(tiny_instance):
    with pytest.raises(ValueError, match="outside jit"):
        jax.jit(lambda i: validate_instance(TINY_CONFIG, i))(tiny_instance)
    with pytest.raises(ValueError, match=r"instance\.speed must have shape"):
        validate_instance(TINY_CONFIG, tiny_instance.replace(speed=jnp.ones((1, 5))))


def test_init_rejects_wrong_shapes(tiny_env, tiny_instance):
    with pytest.raises(ValueError, match="customer_xy"):
        tiny_env.init(tiny_instance.replace(customer_xy=jnp.zeros((5, 2))), 1, 2)
    with pytest.raises(ValueError, match="speed"):
        tiny_env.init(tiny_instance.replace(speed=jnp.ones((2, 4))), 1, 2)
    batched = jax.tree.map(lambda x: jnp.stack([x, x]), tiny_instance)
    with pytest.raises(ValueError, match="vmap"):
        tiny_env.init(batched, 1, 2)
    with pytest.raises(ValueError, match="k1"):
        tiny_env.init(tiny_instance, jnp.asarray([1, 1]), 2)
