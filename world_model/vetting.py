"""The checks a synthetic transition must pass, each a pure function over a batch of candidates.

    manifold     keep when p(s, a) <= E_t; the rollout is truncated once p(s, a) > E_max
    sensitivity  K perturbations (sigma in normalised units) of the current state and action; discard when the
                 variance of the predicted next state, averaged over dimensions, exceeds S_t
    MC dropout   k_mc stochastic passes; discard when their standard deviation, averaged over dimensions,
                 exceeds D_t
    penalty      R_new = R / (1 + K_pen * max(0, p - l_p))

The paper prints the penalty as R / (1 + K (l_p - p)), which would raise the reward of pairs further off the
manifold (p > l_p makes the denominator smaller); the authors' code penalises as written here. Note that for a
negative reward the division moves it towards zero.

Thresholds are numbers or quantiles of the same statistic on real data ("q0.95"), resolved by `calibrate`.
Perturbations touch only the current (last) window position: the history is real data or already-vetted
predictions, and this keeps the check at 10 LSTM cells per perturbation (see `world_model.dynamics`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


def manifold_masks(p: jax.Array, e_t: float, e_max: float) -> tuple[jax.Array, jax.Array]:
    """(accepted, truncate): p <= E_t passes; p > E_max ends the rollout."""
    return p <= e_t, p > e_max


def reward_penalty_factor(p: jax.Array, k_pen: float, l_p: float) -> jax.Array:
    """1 / (1 + K max(0, p - l_p)): 1 on the manifold, smaller the further off it."""
    return 1.0 / (1.0 + k_pen * jnp.maximum(0.0, p - l_p))


def spread(samples: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(variance, std) across the leading sample axis, averaged over the state dimensions."""
    return samples.var(0).mean(-1), samples.std(0).mean(-1)


def perturb(key: jax.Array, x: jax.Array, count: int, sigma: float) -> jax.Array:
    """`count` Gaussian perturbations of x: [count, *x.shape]."""
    return x[None] + sigma * jax.random.normal(key, (count, *x.shape))


class Thresholds(NamedTuple):
    """Resolved numbers (see `calibrate`); the paper's symbols."""

    E_t: float
    E_max: float
    S_t: float
    D_t: float
    l_p: float


def parse_threshold(value) -> tuple[str, float]:
    """("quantile", q) for "q0.95", ("absolute", x) for a number or numeric string."""
    if isinstance(value, str) and value.startswith("q"):
        q = float(value[1:])
        if not 0.0 <= q <= 1.0:
            raise ValueError(f"threshold {value!r}: a quantile must be in [0, 1]")
        return "quantile", q
    try:
        return "absolute", float(value)
    except ValueError:
        raise ValueError(f"threshold {value!r}: use a number or a quantile such as 'q0.95'") from None


def calibrate(value, statistic_on_real_data) -> float:
    kind, x = parse_threshold(value)
    return float(np.quantile(np.asarray(statistic_on_real_data), x)) if kind == "quantile" else x
