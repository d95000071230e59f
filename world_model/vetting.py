"""The vetting checks a synthetic transition must pass, each a pure function over a batch of candidates.

The penalty and the default sensitivity statistic differ from the paper's formulas (docs/morebrac.md says why).
Thresholds are numbers or quantiles of the same statistic on real data ("q0.95"), resolved by `calibrate`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


def manifold_masks(p: jax.Array, e_t: float, e_max: float) -> tuple[jax.Array, jax.Array]:
    """(accepted, truncate): p <= E_t passes; p > E_max ends the rollout."""
    return p <= e_t, p > e_max


def penalty_growth(p: jax.Array, k_pen: float, l_p: float) -> jax.Array:
    return 1.0 + k_pen * jnp.maximum(0.0, p - l_p)


def reward_penalty_factor(p: jax.Array, k_pen: float, l_p: float) -> jax.Array:
    """The attenuation of a positive reward; a negative one is multiplied by the growth (`penalised_reward`)."""
    return 1.0 / penalty_growth(p, k_pen, l_p)


def penalised_reward(rewards: jax.Array, p: jax.Array, k_pen: float, l_p: float) -> jax.Array:
    """R / g for R >= 0, R * g for R < 0: never above R, and non-increasing in p for either sign."""
    growth = penalty_growth(p, k_pen, l_p)
    return jnp.where(rewards >= 0, rewards / growth, rewards * growth)


SENSITIVITY_STATISTICS = ("delta", "next_state")
SENSITIVITY_SCOPES = ("window", "last")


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


THRESHOLD_FORMS = "a finite number or a quantile 'q<p>' of real data with p in [0, 1], such as 'q0.95'"


def parse_threshold(value) -> tuple[str, float]:
    """("quantile", q) for "q0.95", ("absolute", x) for a finite number; anything else is a ValueError."""
    if isinstance(value, str) and value.strip().startswith("q"):
        try:
            q = float(value.strip()[1:])
        except ValueError:
            q = np.nan
        if not 0.0 <= q <= 1.0:
            what = "a quantile must be in [0, 1]" if np.isfinite(q) else f"use {THRESHOLD_FORMS}"
            raise ValueError(f"threshold {value!r}: {what}")
        return "quantile", q
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = np.nan
    if not np.isfinite(x):
        raise ValueError(f"threshold {value!r}: use {THRESHOLD_FORMS}")
    return "absolute", x


def calibrate(value, statistic_on_real_data) -> float:
    kind, x = parse_threshold(value)
    return float(np.quantile(np.asarray(statistic_on_real_data), x)) if kind == "quantile" else x
