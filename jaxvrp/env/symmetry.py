"""The eight symmetries of the square map (the dihedral group of the square), as maps of
instances: rotations by multiples of 90 degrees and reflections about the map's centre.

Distances between nodes are unchanged by each of them, and so are the travel times, the
windows, the service times, the prices and the reveal times: an instance and any of its
images play the same day (the same decisions give the same rewards) while a policy that
reads coordinates sees eight different inputs. Training uses them as POMO does (Kwon et
al. 2020): the copies of an instance that share a baseline are its images
(`TrainConfig.augment`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxvrp.env.types import Instance

NUM_SYMMETRIES = 8


def symmetric_point(xy: jax.Array, index: jax.Array, grid_size: float) -> jax.Array:
    """[..., 2] the image of points `xy` in [0, grid_size]^2 under symmetry `index` in
    0..7 ([] int, traced or not; taken mod 8): bit 2 swaps x and y (the reflection
    about the diagonal), then bit 0 reflects x (x -> grid_size - x) and bit 1 reflects y.
    0 is the identity; 3 is the half turn; 5 and 6 are the quarter turns. Integer
    coordinates stay integers (each image is exact in float32)."""
    index = jnp.asarray(index, jnp.int32) % NUM_SYMMETRIES
    x, y = xy[..., 0], xy[..., 1]
    swap = (index & 4) != 0
    x, y = jnp.where(swap, y, x), jnp.where(swap, x, y)
    x = jnp.where((index & 1) != 0, grid_size - x, x)
    y = jnp.where((index & 2) != 0, grid_size - y, y)
    return jnp.stack([x, y], axis=-1)


def symmetric_instance(instance: Instance, index: jax.Array, grid_size: float) -> Instance:
    """`instance` (one, unbatched; vmap for batches) with its depot and customers moved
    by symmetry `index` (`symmetric_point`) of the map [0, grid_size]^2; everything else
    (windows, prices, reveal times, speeds, sizes) unchanged. Padding rows move too
    (they are never read)."""
    return instance.replace(
        depot_xy=symmetric_point(instance.depot_xy, index, grid_size),
        customer_xy=symmetric_point(instance.customer_xy, index, grid_size),
    )
