"""Seeds as a leading array axis: one program trains and evaluates every seed, on one device or several.

On several devices (the GPUs of a host) the seed axis of the training state is sharded over a one-axis mesh
(`jax.sharding`) and the dataset is replicated; the jitted epoch is the same program, which XLA partitions so
that each device runs its N / D seeds with no communication. Seed k's keys do not depend on the device count.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def seed_keys(config) -> jax.Array:
    """Seed k of a run is PRNGKey(seed + k), whatever num_seeds is: runs of different sizes agree per seed."""
    return jax.vmap(jax.random.PRNGKey)(jnp.arange(config.seed, config.seed + config.num_seeds))


def vmap_seeds(fn: Callable, in_axes: tuple | int = 0) -> Callable:
    """`jax.vmap(fn, in_axes)` over the seed axis. With a single seed, `fn` runs unbatched and the axis is added
    back: XLA's CPU backend runs batched matrix products of batch 1 slower than plain ones (docs/benchmarks.md)."""
    vmapped = jax.vmap(fn, in_axes=in_axes)

    def call(*args):
        axes = in_axes if isinstance(in_axes, tuple) else (in_axes,) * len(args)
        batched = [a for a, axis in zip(args, axes) if axis == 0]
        if {x.shape[0] for a in batched for x in jax.tree.leaves(a)} != {1}:
            return vmapped(*args)
        unbatched = [jax.tree.map(lambda x: x[0], a) if axis == 0 else a for a, axis in zip(args, axes)]
        return jax.tree.map(lambda x: x[None], fn(*unbatched))

    return call


class SeedPlacement(NamedTuple):
    """Where seeds live: `mesh` None is the single-device program, else the seed axis is split over the mesh."""

    mesh: Mesh | None = None

    @property
    def num_devices(self) -> int:
        return 1 if self.mesh is None else self.mesh.size

    def seeds(self, tree: Any) -> Any:
        """Put a pytree with a leading seed axis on the devices, split along that axis."""
        if self.mesh is None:
            return tree
        return jax.device_put(tree, NamedSharding(self.mesh, PartitionSpec("seeds")))

    def replicated(self, tree: Any) -> Any:
        """Put a pytree every seed reads (the dataset, a frozen world model) on every device."""
        if self.mesh is None:
            return tree
        return jax.device_put(tree, NamedSharding(self.mesh, PartitionSpec()))


def seed_placement(num_seeds: int, num_devices: int = 0, devices: list | None = None) -> SeedPlacement:
    """`num_devices` devices (0: the most of the available ones that split `num_seeds` evenly)."""
    devices = jax.devices() if devices is None else devices
    if num_devices < 0 or num_devices > len(devices):
        raise ValueError(f"num_devices is {num_devices}, but {len(devices)} {devices[0].platform} device(s) are "
                         f"available; use 0 (automatic) or a number up to {len(devices)}")
    automatic = max(d for d in range(1, len(devices) + 1) if num_seeds % d == 0)
    if num_devices == 0:
        num_devices = automatic
    elif num_seeds % num_devices:
        raise ValueError(f"num_seeds ({num_seeds}) must be a multiple of num_devices ({num_devices}): each device "
                         f"trains num_seeds / num_devices seeds; change one of them (num_devices 0 picks "
                         f"{automatic} here)")
    if num_devices == 1:
        return SeedPlacement()
    return SeedPlacement(Mesh(np.array(devices[:num_devices]), ("seeds",)))
