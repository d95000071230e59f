"""Sampling batches from transitions held on the device."""

from __future__ import annotations

import jax

from offrl.datasets import Transitions


def sample_uniform(key: jax.Array, data: Transitions, shape: tuple[int, ...]) -> Transitions:
    """Transitions drawn uniformly with replacement, with leading dimensions `shape`."""
    idx = jax.random.randint(key, shape, 0, data.rewards.shape[0])
    return jax.tree.map(lambda x: x[idx], data)
