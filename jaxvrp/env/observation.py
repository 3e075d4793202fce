"""The k-nearest observation of the acting vehicle: its k2 nearest PENDING customers and
k1 nearest other vehicles.

The k nearest of C candidates (by squared distance, ties to the lower index) are chosen
by one of two methods, picked statically from C and the number of slots S
(`selection_method`, measured on XLA:CPU, docs/design.md):

- "ranks" (small C, or C <= 256 for a near-full view): a candidate's rank (the number
  of candidates strictly nearer) is accumulated over a Python-unrolled loop of
  elementwise compares that XLA fuses into one kernel; slot s then takes the candidate
  of rank s. O(C^2) work and a program that grows with C, but no sort: the fastest form
  up to about a hundred candidates (a few hundred for a near-full view).
- "top_k": `lax.top_k` of the negated distances, O(C log S) with a program whose size
  does not depend on C (XLA's top-k keeps equal keys in index order, so ties go to the
  lower index as in "ranks").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxvrp.env.constants import PENDING
from jaxvrp.env.padding import present_vehicles
from jaxvrp.env.types import Instance, Observation, State

SELECTION_METHODS = ("ranks", "top_k")
# "ranks" while C <= RANKS_MAX_CANDIDATES, or C <= RANKS_MAX_FULL for a near-full view
# (S > C / 2, where top-k is a whole sort): the crossovers measured on XLA:CPU. The
# unrolled part of a program never exceeds RANKS_MAX_FULL candidates.
RANKS_MAX_CANDIDATES = 128
RANKS_MAX_FULL = 256


def node_position(instance: Instance, node: jax.Array) -> jax.Array:
    """[..., 2] float32: position of node(s) (0 = depot, j = customer j), gathered from
    the customers directly (no [N+1, 2] concatenation, one XLA kernel fewer)."""
    xy = jnp.take(instance.customer_xy, jnp.maximum(node - 1, 0), axis=0, mode="clip")
    return jnp.where((node == 0)[..., None], instance.depot_xy, xy)


def squared_norm(xy: jax.Array) -> jax.Array:
    """[...] squared length of [..., 2] vectors (explicit adds: XLA:CPU routes tiny
    float reductions through slow library calls)."""
    return xy[..., 0] * xy[..., 0] + xy[..., 1] * xy[..., 1]


def nearest_ranks(sq_dist: jax.Array, candidate: jax.Array) -> jax.Array:
    """[C] int32: rank of each candidate by (squared distance, index), counting only
    candidates; non-candidates get rank C."""
    c = sq_dist.shape[0]
    big = jnp.finfo(sq_dist.dtype).max
    key = jnp.where(candidate, sq_dist, big)
    idx = jnp.arange(c)
    rank = jnp.zeros((c,), jnp.int32)
    for i in range(c):  # unrolled: one fused elementwise kernel, no [C, C] temporary
        nearer = (key[i] < key) | ((key[i] == key) & (i < idx))
        rank = rank + (nearer & candidate[i]).astype(jnp.int32)
    return jnp.where(candidate, rank, c)


def slot_ids(rank: jax.Array, k: jax.Array, num_slots: int) -> jax.Array:
    """[S] int32: 1 + the index of the candidate of rank s in slot s (for s < k), 0 where
    the slot stays empty. One output, so XLA computes it in a single kernel."""
    slots = jnp.arange(num_slots)
    ids = jnp.zeros((num_slots,), jnp.int32)
    for j in range(rank.shape[0]):  # unrolled, fused
        ids = ids + jnp.where(rank[j] == slots, j + 1, 0)
    return jnp.where(slots < k, ids, 0)


def selection_method(num_candidates: int, num_slots: int) -> str:
    """The faster exact method for S = `num_slots` nearest of C = `num_candidates`
    (static sizes): "ranks" for small C, else "top_k" (module docstring)."""
    c, s = num_candidates, num_slots
    if c <= RANKS_MAX_CANDIDATES or (c <= RANKS_MAX_FULL and 2 * s > c):
        return "ranks"
    return "top_k"


def nearest_slots(
    sq_dist: jax.Array,
    candidate: jax.Array,
    k: jax.Array,
    num_slots: int,
    method: str | None = None,
) -> jax.Array:
    """[S] int32: 1 + the index of the s-th nearest candidate in slot s (s < k, nearest
    first by (squared distance, index)), 0 where the slot stays empty. `method` None picks
    `selection_method(C, S)`; both methods give the same slots."""
    c = sq_dist.shape[0]
    method = selection_method(c, num_slots) if method is None else method
    if method not in SELECTION_METHODS:
        raise ValueError(f"method must be one of {SELECTION_METHODS}; got {method!r}")
    if num_slots == 0:
        return jnp.zeros((0,), jnp.int32)
    if method == "ranks":
        return slot_ids(nearest_ranks(sq_dist, candidate), k, num_slots)
    key = jnp.where(candidate, -sq_dist, -jnp.inf)
    _, idx = jax.lax.top_k(key, num_slots)
    filled = candidate[idx] & (jnp.arange(num_slots) < k)
    return jnp.where(filled, idx + 1, 0).astype(jnp.int32)


def _take_rows(table: jax.Array, ids: jax.Array) -> jax.Array:
    """[S, F]: rows of `table` [C, F] for the slot ids of `slot_ids`, zeros where empty."""
    rows = jnp.take(table, jnp.maximum(ids - 1, 0), axis=0, mode="clip")
    return jnp.where((ids > 0)[:, None], rows, 0.0)


def _customer_table(state: State, pos: jax.Array, keep=None) -> tuple[jax.Array, jax.Array]:
    """(features [N, 8] of every customer relative to `pos` and to now, squared
    distances [N]); with `keep` [N] bool, zeros in the rows it does not keep (each
    column masked before they are joined, so a reader of some columns costs only
    those: XLA slices a concatenation into its operands)."""
    inst, t = state.instance, state.time
    rel = inst.customer_xy - pos  # [N, 2]
    sq = squared_norm(rel)
    columns = [
        rel[:, 0],
        rel[:, 1],
        jnp.sqrt(sq),
        inst.ready - t,
        inst.due - t,
        inst.service,
        inst.has_tw.astype(jnp.float32),
        inst.price,
    ]
    if keep is not None:
        columns = [jnp.where(keep, c, 0.0) for c in columns]
    return jnp.stack(columns, axis=1), sq


def _vehicle_table(state: State, pos: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(features [M, 5] of every vehicle relative to `pos` and to now, squared
    distances [M])."""
    vrel = node_position(state.instance, state.vehicle_node) - pos  # [M, 2]
    vsq = squared_norm(vrel)
    table = jnp.concatenate(
        [
            vrel,
            jnp.sqrt(vsq)[:, None],
            (state.vehicle_avail - state.time)[:, None],
            state.vehicle_done.astype(jnp.float32)[:, None],
        ],
        axis=1,
    )
    return table, vsq


def _observation(state, pos, customer_features, cust_ids, vehicle_features, veh_ids, veh_mask):
    depot_rel = state.instance.depot_xy - pos
    return Observation(
        self_features=jnp.stack([pos[0], pos[1], state.time]),
        depot_features=jnp.concatenate([depot_rel, jnp.sqrt(squared_norm(depot_rel))[None]]),
        customer_features=customer_features,
        customer_nodes=cust_ids,
        customer_mask=cust_ids > 0,
        action_mask=jnp.concatenate([jnp.ones((1,), bool), cust_ids > 0]),
        vehicle_features=vehicle_features,
        vehicle_ids=veh_ids,
        vehicle_mask=veh_mask,
        vehicle=state.vehicle,
    )


def build_observation(
    state: State,
    k1: jax.Array,
    k2: jax.Array,
    max_k1: int,
    max_k2: int,
    method: str | None = None,
) -> Observation:
    """The acting vehicle's view with k1 vehicles and k2 customers in static buffers
    of `max_k1` and `max_k2` slots. k1, k2 must already lie in [0, max_k1], [1, max_k2];
    padding customers are never PENDING and padding vehicles are never candidates, so a
    k above the instance's own size leaves the extra slots empty. `method`: of
    `nearest_slots` (None: by the sizes)."""
    v = state.vehicle
    pos = node_position(state.instance, state.vehicle_node[v])  # [2]
    # Customers: the k2 nearest PENDING ones.
    table, sq = _customer_table(state, pos)
    cust_ids = nearest_slots(sq, state.status == PENDING, k2, max_k2, method)  # = node ids
    # Vehicles: the k1 nearest others, done ones included.
    vtable, vsq = _vehicle_table(state, pos)
    m = state.vehicle_node.shape[0]
    others = (jnp.arange(m) != v) & present_vehicles(state.instance)
    veh_ids = nearest_slots(vsq, others, k1, max_k1, method)
    return _observation(
        state,
        pos,
        _take_rows(table, cust_ids),
        cust_ids,
        _take_rows(vtable, veh_ids),
        jnp.maximum(veh_ids - 1, 0),
        veh_ids > 0,
    )


def node_order_observation(state: State) -> Observation:
    """The fully observable view with its slots in node order instead of by distance:
    customer slot j-1 holds node j while it is PENDING (empty otherwise), vehicle slot i
    the i-th other vehicle by index (the acting one left out, padding vehicles empty).
    The same slots as `build_observation(state, M-1, N, M-1, N)`, permuted, with no
    sort: O(N + M). A policy that is equivariant to slot permutations (both variants
    are) gives it the same distribution over nodes."""
    v = state.vehicle
    pos = node_position(state.instance, state.vehicle_node[v])
    pending = state.status == PENDING
    table, _ = _customer_table(state, pos, keep=pending)
    n = table.shape[0]
    cust_ids = jnp.where(pending, jnp.arange(1, n + 1, dtype=jnp.int32), 0)
    vtable, _ = _vehicle_table(state, pos)
    m = vtable.shape[0]
    others = jnp.arange(m - 1, dtype=jnp.int32)
    others = jnp.where(others < v, others, others + 1)  # every index but v's, in order
    veh_mask = present_vehicles(state.instance)[others]
    return _observation(
        state,
        pos,
        table,
        cust_ids,
        jnp.where(veh_mask[:, None], vtable[others], 0.0),
        jnp.where(veh_mask, others, 0),
        veh_mask,
    )
