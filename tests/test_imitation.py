"""Imitation of a guide (`jaxvrp.train.imitation`): the labelling policy plays the student
and records the teacher's choice, the labels are the teacher's, and fitting to them
brings the student's choices toward the teacher's."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxvrp import VRPTW, EnvConfig, ModelConfig, PolicyModel
from jaxvrp.eval import fixed_instances, make_evaluator
from jaxvrp.policy.model import ModelPolicy
from jaxvrp.train import losses
from jaxvrp.train.imitation import (
    LabellingPolicy,
    collect_labels,
    fit_labels,
    merge_labels,
    slot_in_view,
)

# One xdist worker runs this module (pyproject: --dist loadgroup): its module fixtures and
# cached programs are built once, not once per worker.
pytestmark = pytest.mark.xdist_group("imitation")

CONFIG = EnvConfig(num_customers=8, num_vehicles=2)
EPISODES = 16
K2_PO = 3  # the PO student's view: 3 of the 8 customers


@pytest.fixture(scope="module")
def setup():
    env = VRPTW(CONFIG)
    model = PolicyModel.create(ModelConfig.small(), CONFIG)
    init = jax.jit(model.init)
    student_params, teacher_params = init(jax.random.key(0)), init(jax.random.key(1))
    student = ModelPolicy(model, student_params, view="fo", greedy=True)
    teacher = ModelPolicy(model, teacher_params, view="fo", greedy=True)
    instances = fixed_instances(CONFIG, EPISODES, 3)
    labels, timing = collect_labels(
        env, LabellingPolicy(student, teacher), jax.random.key(2), instances, chunk=8,
        progress=False,
    )  # fmt: skip
    return env, model, student_params, teacher_params, instances, labels, timing


@pytest.fixture(scope="module")
def choices(setup):
    """choices(params, labels) [E, T]: the node a greedy FO policy of `params` picks on
    each recorded state (one compiled pass for every test)."""
    _, model, *_ = setup
    logits = jax.jit(lambda p, i, s, v: model.apply_batch(p, i, s, v)[0])

    def choose(params, labels):
        out = logits(params, labels.instances, labels.states, labels.valid)
        return np.argmax(np.asarray(out), axis=-1)

    return choose


@functools.cache
def _evaluator(env, model):
    """The greedy FO policy of a parameter set played on instances, jitted once."""
    return jax.jit(make_evaluator(env, lambda p: ModelPolicy(model, p, view="fo", greedy=True)))


def _own_rewards(env, model, params, instances):
    k1 = jnp.full((EPISODES,), CONFIG.num_vehicles - 1, jnp.int32)
    k2 = jnp.full((EPISODES,), CONFIG.num_customers, jnp.int32)
    run = _evaluator(env, model)
    return np.asarray(run(params, jax.random.key(0), instances, k1, k2)["reward"])


def test_labelling_plays_the_student_and_labels_each_state_with_the_teachers_choice(setup, choices):
    env, model, student_params, teacher_params, instances, labels, timing = setup
    assert labels.num_episodes == EPISODES and timing["labels"] == labels.num_labels > 0
    assert timing["labels_per_s"] > 0 and timing["compile_s"] > 0
    # mix 0: the episodes are the student's own (greedy, so its rewards exactly)
    np.testing.assert_allclose(labels.reward, _own_rewards(env, model, student_params, instances))
    # each live decision's label is the teacher's most likely node on that recorded state
    live = labels.valid
    np.testing.assert_array_equal(labels.label[live], choices(teacher_params, labels)[live])
    # and the teacher disagrees with the student somewhere, so the test can tell them apart
    assert np.any(choices(student_params, labels)[live] != labels.label[live])


def test_labelling_with_mix_one_plays_the_teacher(setup):
    env, model, student_params, teacher_params, instances, _, _ = setup
    student = ModelPolicy(model, student_params, view="fo", greedy=True)
    teacher = ModelPolicy(model, teacher_params, view="fo", greedy=True)
    played, _ = collect_labels(
        env, LabellingPolicy(student, teacher, mix=1.0), jax.random.key(2), instances,
        progress=False,
    )  # fmt: skip
    np.testing.assert_allclose(played.reward, _own_rewards(env, model, teacher_params, instances))


def test_fitting_to_the_labels_brings_the_student_to_the_teachers_choices(setup, choices):
    env, model, student_params, _, instances, labels, _ = setup
    # a teacher without scores gives every label an infinite margin; here half the
    # episodes get a margin below min_margin, and their labels must not count
    assert np.all(np.isinf(labels.margin[labels.valid]))
    low = (np.arange(EPISODES) % 2 == 0)[:, None] & labels.valid
    # and labels outside the student's view (-1) must not count either
    outside = (np.arange(EPISODES) % 4 == 1)[:, None] & (np.cumsum(labels.valid, 1) == 1)
    marked = labels.replace(
        margin=np.where(low, 0.1, labels.margin), label=np.where(outside, -1, labels.label)
    )
    params, history = fit_labels(
        model, student_params, marked, jax.random.key(4), epochs=6, batch_episodes=8,
        learning_rate=3e-3, min_margin=0.5, progress=False,
    )  # fmt: skip
    assert len(history) == 6 and outside.sum() == EPISODES // 4
    assert history[0]["labels_used"] == int((labels.valid & ~low & ~outside).sum())
    assert history[-1]["imitation_loss"] < history[0]["imitation_loss"]
    live = labels.valid & ~low
    agree = np.mean(choices(params, labels)[live] == labels.label[live])
    was = np.mean(choices(student_params, labels)[live] == labels.label[live])
    assert agree > was + 0.2, (was, agree)


@pytest.fixture(scope="module")
def po_labels(setup):
    """A PO student at (1, K2_PO) labelled by a PO teacher of the same view."""
    env, model, student_params, teacher_params, instances, _, _ = setup
    student = ModelPolicy(model, student_params, view="po", greedy=True)
    teacher = ModelPolicy(model, teacher_params, view="po", greedy=True)
    labels, timing = collect_labels(
        env, LabellingPolicy(student, teacher), jax.random.key(2), instances, view="po",
        k2=K2_PO, progress=False,
    )  # fmt: skip
    return labels, timing


def test_po_labels_are_the_teachers_slots_in_the_students_view(setup, po_labels):
    _, model, student_params, teacher_params, _, _, _ = setup
    labels, timing = po_labels
    obs, live = labels.states, labels.valid
    assert labels.view == "po" and np.asarray(obs.customer_mask).sum(-1).max() == K2_PO
    assert timing["outside"] == 0.0 and np.all(labels.label[live] >= 0)
    greedy = jax.jit(lambda p, i, o, v: jnp.argmax(model.apply_batch(p, i, o, v)[0], -1))
    taught = np.asarray(greedy(teacher_params, labels.instances, obs, live))
    np.testing.assert_array_equal(labels.label[live], taught[live])
    own = np.asarray(greedy(student_params, labels.instances, obs, live))
    assert np.any(own[live] != labels.label[live])  # the test can tell them apart
    with pytest.raises(ValueError, match="one view"):
        merge_labels(labels, setup[5])


def test_a_node_maps_to_its_slot_in_the_view_and_outside_it_to_minus_one(po_labels):
    obs, live = po_labels[0].states, po_labels[0].valid
    nodes, mask = np.asarray(obs.customer_nodes), np.asarray(obs.customer_mask)
    first = mask[..., 0] & live  # decisions whose view holds a customer
    assert first.sum() > 10
    at_slot = np.asarray(slot_in_view(obs, jnp.asarray(nodes[..., 0]), jnp.asarray(first)))
    np.testing.assert_array_equal(at_slot[first], 1)
    customers = np.arange(1, CONFIG.num_customers + 1)
    seen = ((nodes[..., None, :] == customers[:, None]) & mask[..., None, :]).any(-1)
    unseen = 1 + np.argmax(~seen, axis=-1)  # the lowest customer the view does not hold
    out = np.asarray(slot_in_view(obs, jnp.asarray(unseen), jnp.asarray(live)))
    np.testing.assert_array_equal(out[live], -1)
    depot = np.asarray(slot_in_view(obs, jnp.zeros_like(obs.customer_nodes[..., 0]), live))
    np.testing.assert_array_equal(depot, 0)


def test_merged_label_sets_hold_every_episode_in_order(setup):
    *_, labels, _ = setup
    both = merge_labels(labels, labels)
    assert both.num_episodes == 2 * EPISODES and both.num_labels == 2 * labels.num_labels
    np.testing.assert_array_equal(both.label[EPISODES:], labels.label)
    np.testing.assert_array_equal(both.instances.due[:EPISODES], labels.instances.due)


def test_imitation_loss_is_the_labels_log_loss_and_leaves_out_labels_it_cannot_choose():
    finfo = jnp.finfo(jnp.float32).min
    logits = jnp.array([[[1.0, 2.0, finfo], [0.5, 0.0, 3.0], [0.0, 0.0, 0.0]]])  # [1, 3, 3]
    label = jnp.array([[1, 2, 2]])  # the first's slot 2 is masked, the label is allowed
    valid = jnp.array([[True, True, False]])
    loss, m = losses.imitation_loss(logits, label, valid)
    expect = -0.5 * (jax.nn.log_softmax(logits[0, 0])[1] + jax.nn.log_softmax(logits[0, 1])[2])
    np.testing.assert_allclose(loss, expect, rtol=1e-6)
    assert float(m["accuracy"]) == 1.0 and float(m["outside"]) == 0.0
    loss, m = losses.imitation_loss(logits, jnp.array([[2, 2, 2]]), valid)  # slot 2 masked
    np.testing.assert_allclose(loss, -jax.nn.log_softmax(logits[0, 1])[2], rtol=1e-6)
    assert float(m["outside"]) == 0.5


def test_bad_settings_raise_naming_the_argument(setup):
    _, model, student_params, _, _, labels, _ = setup
    student = ModelPolicy(model, student_params, view="fo", greedy=True)
    with pytest.raises(ValueError, match="mix"):
        LabellingPolicy(student, student, mix=1.5)
    with pytest.raises(ValueError, match="teacher"):
        LabellingPolicy(student, None)
    with pytest.raises(ValueError, match="batch_episodes"):
        fit_labels(model, student_params, labels, jax.random.key(0), batch_episodes=EPISODES + 1)
    with pytest.raises(ValueError, match="epochs"):
        fit_labels(model, student_params, labels, jax.random.key(0), epochs=0)
    policy = LabellingPolicy(student, student)
    with pytest.raises(ValueError, match="view"):
        collect_labels(setup[0], policy, jax.random.key(0), setup[4], view="full")
    with pytest.raises(ValueError, match=r"k2 must be an int in \[1, 8\]"):
        collect_labels(setup[0], policy, jax.random.key(0), setup[4], view="po", k2=9)
