"""Imitation of a stronger guide: DAgger, and expert iteration over lookahead.

A guide that decides better than the policy but too slowly to deploy (lookahead at
decision time, `jaxvrp.make_lookahead_policy`, or the rolling horizon,
`jaxvrp.eval.rolling.RollingHorizonPolicy`) labels the states the current policy visits
with its own choice; the policy is then fitted to those labels by a cross-entropy (the
guidance MACOPO has, with a one-hot guide), the labelled sets of every round aggregated
(DAgger, Ross et al. 2011). With lookahead over the policy's own earlier self as the
guide this is expert iteration, as AlphaZero distils its search; the labels are made in
JAX, batched, with no solver process.

- `LabellingPolicy(student, teacher, mix)`: a rollout `Policy` that asks both, plays the
  student's choice (the teacher's with probability `mix`, DAgger's beta) and records the
  teacher's in `info["label"]`; one `rollout` collects the states and their labels.
- `collect_labels` plays it on a set of instances and keeps each episode's states, or
  for a PO student its observations (`Labels`, on the host; `merge_labels` aggregates
  rounds).
- `fit_labels` fits a policy's parameters to them (`losses.imitation_loss`, Adam, whole
  episodes per minibatch so each builds its per-episode cache once).

Labels are slots of the student's view. With `view="fo"` (stage 1's policy) the
student reads the FO view in node order (`PolicyModel.apply_batch` on the recorded
states), so a label is the teacher's node; with `view="po"` (a PO student at (k1, k2))
it reads the acting vehicle's recorded observations, and the teacher's node becomes its
slot there (0 the depot, 1 + j the j-th customer slot), or -1 where the teacher chose a
customer outside the view (a teacher that sees more than the student: such labels are
kept, counted and not fitted). A PO student's teacher should see what it sees: the
rolling horizon with `view="po"` plans on the acting vehicle's observation only.

The teacher is handed the whole state, true unknowns included. Lookahead reads none of
them (it plays on resampled futures) and the rolling horizon plans at the mean speed on
the revealed customers, so their labels are what a dispatcher could know; a teacher
that reads the realised speeds or hidden customers (the hindsight plan) gives hindsight
labels, and a student of it must be reported as trained on them.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from jaxvrp.env.dynamics import VRPTW
from jaxvrp.env.rollout import episode_outcomes, rollout
from jaxvrp.env.types import Instance, Observation, State, TimeStep
from jaxvrp.policy.model import PolicyModel
from jaxvrp.train import losses

Params = Any


@dataclasses.dataclass(frozen=True)
class LabellingPolicy:
    """Plays `student` (or `teacher`, with probability `mix`) and records the teacher's
    choice: `info["label"]` [] int32, `info["margin"]` [] float32 (by how much the
    teacher's choice beat its next best candidate, where the teacher scores them, as
    lookahead does; +inf otherwise) and `info["played_teacher"]` [] bool. Both are
    rollout policies; their carries are kept side by side."""

    student: Any
    teacher: Any
    mix: float = 0.0

    def __post_init__(self):
        if not (isinstance(self.mix, int | float) and 0.0 <= self.mix <= 1.0):
            raise ValueError(f"mix must be a probability in [0, 1]; got {self.mix!r}")
        for name in ("student", "teacher"):
            if not callable(getattr(self, name)):
                raise ValueError(f"{name} must be a rollout policy (a callable)")

    def init_carry(self, states: State) -> Any:
        def carry_of(policy):
            return policy.init_carry(states) if hasattr(policy, "init_carry") else None

        return carry_of(self.student), carry_of(self.teacher)

    def __call__(self, key: jax.Array, state: State, timestep: TimeStep, carry: Any):
        k_student, k_teacher, k_mix = jax.random.split(key, 3)
        student_carry, teacher_carry = carry
        node, _, student_carry = self.student(k_student, state, timestep, student_carry)
        label, teacher_info, teacher_carry = self.teacher(k_teacher, state, timestep, teacher_carry)
        teach = jax.random.bernoulli(k_mix, self.mix)
        info = {
            "label": label.astype(jnp.int32),
            "margin": _margin(teacher_info),
            "played_teacher": teach,
        }
        return jnp.where(teach, label, node), info, (student_carry, teacher_carry)


def _margin(info: dict) -> jax.Array:
    """[] how much better the teacher's choice scored than its next best candidate (a
    lookahead's mean returns, `info["returns"]`); +inf for a teacher without scores."""
    if "returns" not in info or info["returns"].shape[-1] < 2:
        return jnp.asarray(jnp.inf, jnp.float32)
    top = jax.lax.top_k(info["returns"], 2)[0]
    gap = top[0] - top[1]
    return jnp.where(jnp.isfinite(gap), gap, jnp.inf).astype(jnp.float32)


@struct.dataclass
class Labels:
    """Labelled episodes, on the host (numpy): `instances` [E], `states` [E, T] (view
    "fo": the recorded states, without their instance; view "po": the acting vehicle's
    recorded observations), `valid` [E, T] (the live decisions), `label` [E, T] int32
    (the teacher's choice as a slot of the view: the node itself for "fo"; for "po" 0
    the depot, 1 + j the j-th customer slot, -1 outside the view; 0 where not live),
    `margin` [E, T] (the teacher's margin, `LabellingPolicy`), `reward` [E] (the total
    reward of the episode as played) and `view` (static)."""

    instances: Instance
    states: State | Observation
    valid: np.ndarray
    label: np.ndarray
    margin: np.ndarray
    reward: np.ndarray
    view: str = struct.field(pytree_node=False, default="fo")

    @property
    def num_episodes(self) -> int:
        return int(self.valid.shape[0])

    @property
    def num_labels(self) -> int:
        return int(self.valid.sum())


def merge_labels(*sets: Labels) -> Labels:
    """The episodes of every set, in order (DAgger's aggregation). Their number of
    steps T must agree (the same environment)."""
    if not sets:
        raise ValueError("merge_labels needs at least one set")
    views = sorted({s.view for s in sets})
    if len(views) > 1:
        raise ValueError(f"merge_labels needs sets of one view; got {', '.join(views)}")
    return jax.tree.map(lambda *x: np.concatenate(x, axis=0), *sets)


def collect_labels(
    env: VRPTW,
    policy: LabellingPolicy,
    key: jax.Array,
    instances: Instance,
    *,
    view: str = "fo",
    k1: int | None = None,
    k2: int | None = None,
    chunk: int | None = None,
    progress: bool = True,
) -> tuple[Labels, dict[str, float]]:
    """Plays `policy` on `instances` [E] at the view (k1, k2) (default the full view,
    M-1 and N), `chunk` episodes at a time (default all; one compiled program), and
    returns the labelled episodes for a student of `view` ("fo": the states and the
    teacher's nodes; "po": the observations and the teacher's slots in them, `Labels`)
    and their timing: `labels`, `seconds` and `labels_per_s` of the runs, the compile
    apart (`compile_s`), and `outside`, the share of the labels outside the view.
    Consumes `key`."""
    cfg = env.config
    if view not in ("fo", "po"):
        raise ValueError(f"view must be 'fo' or 'po'; got {view!r}")
    k1 = cfg.num_vehicles - 1 if k1 is None else k1
    k2 = cfg.num_customers if k2 is None else k2
    for name, value, top in (("k1", k1, cfg.num_vehicles - 1), ("k2", k2, cfg.num_customers)):
        if not (isinstance(value, int) and 1 <= value <= top):
            raise ValueError(f"{name} must be an int in [1, {top}]; got {value!r}")
    count = int(instances.due.shape[0])
    chunk = count if chunk is None else min(chunk, count)
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1; got {chunk}")

    @jax.jit
    def play(key, instances):
        b = instances.due.shape[0]
        states, ts = jax.vmap(env.init)(
            instances, jnp.full((b,), k1, jnp.int32), jnp.full((b,), k2, jnp.int32)
        )
        final, _, traj = rollout(
            env, policy, key, states, ts, policy.init_carry(states),
            record_states=view == "fo", record_observations=view == "po",
        )  # fmt: skip
        reward = episode_outcomes(final, traj)["reward"]
        label = traj.info["label"]
        if view == "fo":
            return traj.state, traj.valid, label, traj.info["margin"], reward
        slot = slot_in_view(traj.observation, label, traj.valid)
        return traj.observation, traj.valid, slot, traj.info["margin"], reward

    keys = jax.random.split(key, count)
    t0 = time.perf_counter()
    first = np.arange(chunk) % count
    compiled = play.lower(keys[first], jax.tree.map(lambda x: x[first], instances)).compile()
    compile_s = time.perf_counter() - t0
    parts = []
    for start in range(0, count, chunk):
        size = min(chunk, count - start)
        idx = np.arange(start, start + chunk) % count  # the last chunk filled with copies
        out = jax.device_get(compiled(keys[idx], jax.tree.map(lambda x, i=idx: x[i], instances)))
        parts.append(jax.tree.map(lambda x, size=size: x[:size], out))
        if progress:
            done = sum(int(p[1].sum()) for p in parts)
            print(f"  labels: {start + size}/{count} episodes, {done} labels", flush=True)
    seconds = time.perf_counter() - t0 - compile_s
    states, valid, label, margin, reward = jax.tree.map(lambda *x: np.concatenate(x), *parts)
    labels = Labels(jax.device_get(instances), states, valid, label, margin, reward, view)
    n = labels.num_labels
    return labels, {
        "labels": n,
        "seconds": seconds,
        "compile_s": compile_s,
        "labels_per_s": n / max(seconds, 1e-9),
        "outside": float((valid & (label < 0)).sum() / max(n, 1)),
    }


def slot_in_view(observation: Observation, node: jax.Array, valid: jax.Array) -> jax.Array:
    """[...] int32 the slot of `node` [...] in `observation` [...] (0 the depot, 1 + j
    the j-th customer slot holding it), -1 where the node is not an observed pending
    customer of the view, 0 where not `valid`."""
    hit = (observation.customer_nodes == node[..., None]) & observation.customer_mask
    slot = jnp.where(hit.any(-1), 1 + jnp.argmax(hit, axis=-1), -1)
    return jnp.where(valid, jnp.where(node == 0, 0, slot), 0).astype(jnp.int32)


def fit_labels(
    model: PolicyModel,
    params: Params,
    labels: Labels,
    key: jax.Array,
    *,
    epochs: int = 8,
    batch_episodes: int = 16,
    learning_rate: float = 1e-4,
    max_grad_norm: float | None = 1.0,
    min_margin: float = 0.0,
    progress: bool = True,
) -> tuple[Params, list[dict[str, float]]]:
    """`params` fitted to `labels` by the cross-entropy toward the teacher's slots
    (`losses.imitation_loss`) on the labels' view: `epochs` passes over the episodes in a
    fresh random order each (from `key`), `batch_episodes` whole episodes a step, Adam.
    Only labels inside the view whose teacher margin is at least `min_margin` count (a
    lookahead's near-ties are noise: its scores are means over a few futures). Returns the
    parameters and one metrics row per epoch (loss, accuracy: the share of the labels
    that are the student's most likely node)."""
    for name, value in (("epochs", epochs), ("batch_episodes", batch_episodes)):
        if not (isinstance(value, int) and value >= 1):
            raise ValueError(f"{name} must be an int >= 1; got {value!r}")
    count = labels.num_episodes
    if count < batch_episodes:
        raise ValueError(
            f"batch_episodes ({batch_episodes}) must be at most the number of labelled "
            f"episodes ({count})"
        )
    opt = optax.adam(learning_rate)
    if max_grad_norm is not None:
        opt = optax.chain(optax.clip_by_global_norm(max_grad_norm), opt)
    opt_state = opt.init(params)

    def loss_fn(params, instances, states, valid, used, label):
        logits, _ = model.apply_batch(params, instances, states, valid)
        return losses.imitation_loss(logits, label, used)

    @jax.jit
    def step(params, opt_state, batch):
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, *batch)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, metrics

    used = labels.valid & (labels.label >= 0) & (labels.margin >= min_margin)
    slots = np.maximum(labels.label, 0)  # outside the view: not used, any slot will do
    history = []
    steps = count // batch_episodes
    for epoch in range(epochs):
        key, sub = jax.random.split(key)
        order = np.asarray(jax.random.permutation(sub, count))
        sums: dict[str, float] = {}
        weight = 0
        for s in range(steps):
            idx = order[s * batch_episodes : (s + 1) * batch_episodes]
            batch = jax.tree.map(
                lambda x, idx=idx: jnp.asarray(x[idx]),
                (labels.instances, labels.states, labels.valid, used, slots),
            )
            params, opt_state, metrics = step(params, opt_state, batch)
            n = int(used[idx].sum())
            for k, v in metrics.items():
                sums[k] = sums.get(k, 0.0) + float(v) * n
            weight += n
        row = {k: v / max(weight, 1) for k, v in sums.items()}
        row |= {"epoch": epoch + 1, "labels_used": int(used.sum())}
        history.append(row)
        if progress:
            print(
                f"  fit: epoch {epoch + 1}/{epochs}, loss {row['imitation_loss']:.4f}, "
                f"accuracy {row['accuracy']:.3f}",
                flush=True,
            )
    return params, history
