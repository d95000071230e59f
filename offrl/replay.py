"""Transitions on the device: uniform batches from a dataset, an epoch of updates on them, and ring buffers for
synthetic data."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from offrl.datasets import Transitions


def sample_uniform(key: jax.Array, data: Transitions, shape: tuple[int, ...]) -> Transitions:
    """Transitions drawn uniformly with replacement, with leading dimensions `shape`."""
    idx = jax.random.randint(key, shape, 0, data.rewards.shape[0])
    return jax.tree.map(lambda x: x[idx], data)


def uniform_epoch(update: Callable[[Any, Transitions], tuple[Any, dict]], batch_shape: tuple[int, ...], steps: int,
                  unroll: int = 1) -> Callable[[Any, Transitions], tuple[Any, dict]]:
    """One seed's epoch as one scan of `steps` steps: each splits the state's `key` (the state is a NamedTuple with a
    `key` field), draws a batch of `batch_shape` transitions uniformly from the data with one half, and runs
    `update(state with the other half as key, batch) -> (state, info)`. The epoch, (state, data) -> (state, info),
    returns the means of info over the steps."""

    def epoch(state, data: Transitions):
        def step(state, _):
            key, sample_key = jax.random.split(state.key)
            batch = sample_uniform(sample_key, data, batch_shape)
            return update(state._replace(key=key), batch)

        state, info = jax.lax.scan(step, state, length=steps, unroll=unroll)
        return state, jax.tree.map(jnp.mean, info)

    return epoch


class RingBuffer(NamedTuple):
    """A fixed-capacity FIFO of transitions on the device; `fill` rows are valid."""

    data: Transitions  # [capacity, ...]
    pointer: jax.Array  # next row to write
    fill: jax.Array

    @classmethod
    def empty(cls, capacity: int, obs_dim: int, action_dim: int) -> RingBuffer:
        z = lambda *shape: jnp.zeros((capacity, *shape), jnp.float32)
        return cls(Transitions(z(obs_dim), z(action_dim), z(), z(obs_dim), z(action_dim), z()),
                   jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

    @property
    def capacity(self) -> int:
        return self.data.rewards.shape[0]

    def add(self, items: Transitions, mask: jax.Array) -> RingBuffer:
        """Append the rows of `items` where `mask` holds, oldest rows overwritten first; fixed shapes throughout."""
        order = jnp.argsort(~mask, stable=True)  # selected rows first, in their order
        count = mask.sum().astype(jnp.int32)
        rank = jnp.arange(mask.shape[0])
        kept = rank < jnp.minimum(count, self.capacity)
        # When more rows arrive than fit, keep the newest `capacity` of them.
        skip = jnp.maximum(count - self.capacity, 0)
        source = order[jnp.minimum(rank + skip, mask.shape[0] - 1)]
        target = jnp.where(kept, (self.pointer + rank) % self.capacity, self.capacity)  # out of range: dropped
        data = jax.tree.map(lambda buf, x: buf.at[target].set(x[source], mode="drop"), self.data, items)
        written = jnp.minimum(count, self.capacity)
        return RingBuffer(data, (self.pointer + written) % self.capacity,
                          jnp.minimum(self.fill + written, self.capacity))

    def sample(self, key: jax.Array, shape: tuple[int, ...]) -> Transitions:
        """Uniform over the valid rows (row 0 when empty: callers mask that case)."""
        idx = jax.random.randint(key, shape, 0, jnp.maximum(self.fill, 1))
        return jax.tree.map(lambda x: x[idx], self.data)
