"""Seeds as a leading array axis: one program trains and evaluates every seed, on one device or several.

On several devices (the GPUs of a host) the seed axis of the training state is sharded over a one-axis mesh
(`jax.sharding`) and the dataset is replicated; the jitted epoch is the same program, which XLA partitions so
that each device runs its N / D seeds with no communication. Seed k's keys do not depend on the device count.

Seed k draws the same keys whatever num_seeds is. Every program is vmapped over seeds (a single seed too:
`vmap_seeds` has no unbatched shortcut), and no program runs a seed axis of length 1: XLA drops a batch dimension
of size 1 and then orders some sums differently (on the CPU backend the gradient of a dense layer differs in the
last bit), so a lone seed would drift from the same seed trained beside others. `SeedPlacement` therefore pads
each device's block to at least `MIN_SEEDS_PER_PROGRAM` rows with copies of its last seed: a single-seed run
trains seed k and an identical copy of it and keeps one. The copy costs a second seed's compute (on a GPU little:
one seed does not fill it). Checkpoints, metrics, evaluation and exported actors hold the real seeds only
(`SeedPlacement.unpad`).

Bit-for-bit agreement across seed counts holds only in part. At 64-wide networks, 1-6 and 8 seeds train seed 0 to the
same bits on the CPU. At 256 wide (batch 256), 1, 2 and 3 seeds agree, and so do 4 and 5, but 6 and 8 differ from
them in the last bits: XLA's CPU dot picks its reduction order by the seed axis's length. Running the seeds as
fixed-size blocks under `lax.map` gives equality at every count on the CPU; the programs here do not do that.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from offrl.config import ConfigError

MIN_SEEDS_PER_PROGRAM = 2


def keys_of_seeds(seed: int, num_seeds: int) -> jax.Array:
    """PRNGKey(seed) .. PRNGKey(seed + num_seeds - 1): seed k of a run is PRNGKey(seed + k), whatever num_seeds is,
    so runs of different sizes agree per seed."""
    return jax.vmap(jax.random.PRNGKey)(jnp.arange(seed, seed + num_seeds))


def seed_keys(config) -> jax.Array:
    """The keys of a run's seeds: keys_of_seeds of its seed and num_seeds."""
    return keys_of_seeds(config.seed, config.num_seeds)


def vmap_seeds(fn: Callable, in_axes: tuple | int = 0) -> Callable:
    """`jax.vmap(fn, in_axes)` over the seed axis, for any number of seeds: one seed is a batch of one, never the
    unbatched function (which rounds differently). Give it at least MIN_SEEDS_PER_PROGRAM seeds per device
    (`SeedPlacement.pad`, `padded_rows`) for results that do not depend on the number of seeds."""
    return jax.vmap(fn, in_axes=in_axes)


def padded_rows(num_seeds: int, num_devices: int = 1) -> np.ndarray:
    """The real seed each row of the padded seed axis computes: device d's block of num_seeds / num_devices seeds,
    then copies of its last seed up to MIN_SEEDS_PER_PROGRAM rows."""
    per_device = num_seeds // num_devices
    rows_per_device = max(per_device, MIN_SEEDS_PER_PROGRAM)
    return np.array([d * per_device + min(j, per_device - 1) for d in range(num_devices)
                     for j in range(rows_per_device)])


def _take(tree: Any, rows: np.ndarray) -> Any:
    return jax.tree.map(lambda x: x[rows], tree)


class SeedPlacement(NamedTuple):
    """Where seeds live: `mesh` None is the single-device program, else the seed axis is split over the mesh.
    The seed axis the programs run holds `num_seeds` seeds padded as `padded_rows` says."""

    mesh: Mesh | None = None
    num_seeds: int = 1

    @property
    def num_devices(self) -> int:
        return 1 if self.mesh is None else self.mesh.size

    @property
    def rows(self) -> np.ndarray:
        """The real seed of each row of the padded axis."""
        return padded_rows(self.num_seeds, self.num_devices)

    @property
    def real_rows(self) -> np.ndarray:
        """The row of the padded axis that holds each real seed."""
        rows = self.rows
        return np.array([int(np.flatnonzero(rows == k)[0]) for k in range(self.num_seeds)])

    @property
    def padded(self) -> bool:
        return len(self.rows) != self.num_seeds

    def pad(self, tree: Any) -> Any:
        """A pytree with a leading axis of the real seeds -> the padded axis the programs run."""
        return _take(tree, self.rows) if self.padded else tree

    def unpad(self, tree: Any) -> Any:
        """A pytree with the padded leading axis -> the real seeds, in order."""
        return _take(tree, self.real_rows) if self.padded else tree

    def seeds(self, tree: Any) -> Any:
        """Put a pytree with a leading (padded) seed axis on the devices, split along that axis."""
        if self.mesh is None:
            return tree
        return jax.device_put(tree, NamedSharding(self.mesh, PartitionSpec("seeds")))

    def replicated(self, tree: Any) -> Any:
        """Put a pytree every seed reads (the dataset, a frozen world model) on every device."""
        if self.mesh is None:
            return tree
        return jax.device_put(tree, NamedSharding(self.mesh, PartitionSpec()))


def seed_placement(num_seeds: int, num_devices: int = 0, devices: list | None = None,
                   rows: str = "num_seeds") -> SeedPlacement:
    """`num_devices` devices (0: the most of the available ones that split `num_seeds` evenly); `rows` names the
    row count in errors (a sweep's members: settings x num_seeds)."""
    devices = jax.devices() if devices is None else devices
    if num_devices < 0 or num_devices > len(devices):
        raise ConfigError(f"num_devices is {num_devices}, but {len(devices)} {devices[0].platform} device(s) are "
                          f"available; use 0 (automatic) or a number up to {len(devices)}")
    automatic = max(d for d in range(1, len(devices) + 1) if num_seeds % d == 0)
    if num_devices == 0:
        num_devices = automatic
    elif num_seeds % num_devices:
        raise ConfigError(f"{rows} ({num_seeds}) must be a multiple of num_devices ({num_devices}): each device "
                          f"trains {rows} / num_devices seeds; change one of them (num_devices 0 picks "
                          f"{automatic} here)")
    if num_devices == 1:
        return SeedPlacement(None, num_seeds)
    return SeedPlacement(Mesh(np.array(devices[:num_devices]), ("seeds",)), num_seeds)
