"""Seeds as a leading array axis: one program trains and evaluates every seed."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp


def seed_keys(config) -> jax.Array:
    """Seed k of a run is PRNGKey(seed + k), whatever num_seeds is: runs of different sizes agree per seed."""
    return jax.vmap(jax.random.PRNGKey)(jnp.arange(config.seed, config.seed + config.num_seeds))


def vmap_seeds(fn: Callable, in_axes: tuple | int = 0) -> Callable:
    """`jax.vmap(fn, in_axes)` over the seed axis. With a single seed, `fn` runs unbatched and the axis is added
    back: XLA's CPU backend runs batched matrix products of batch 1 at about half the speed of plain ones."""
    vmapped = jax.vmap(fn, in_axes=in_axes)

    def call(*args):
        axes = in_axes if isinstance(in_axes, tuple) else (in_axes,) * len(args)
        batched = [a for a, axis in zip(args, axes) if axis == 0]
        if {x.shape[0] for a in batched for x in jax.tree.leaves(a)} != {1}:
            return vmapped(*args)
        unbatched = [jax.tree.map(lambda x: x[0], a) if axis == 0 else a for a, axis in zip(args, axes)]
        return jax.tree.map(lambda x: x[None], fn(*unbatched))

    return call
