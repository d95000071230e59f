"""The checks a synthetic transition must pass, each a pure function over a batch of candidates.

    manifold     keep when p(s, a) <= E_t; the rollout is truncated once p(s, a) > E_max
    sensitivity  K perturbations (sigma in normalised units) of the input states and actions (the whole window by
                 default, or only its last position); discard when the variance over the perturbations of the
                 predicted change delta(s, a), averaged over dimensions, exceeds S_t
    MC dropout   k_mc stochastic passes; discard when their standard deviation, averaged over dimensions,
                 exceeds D_t
    penalty      R_new = R / (1 + x) for R >= 0 and R * (1 + x) for R < 0, x = K_pen * max(0, p - l_p)

The paper prints the penalty as R / (1 + K (l_p - p)), which would raise the reward of pairs further off the
manifold (p > l_p makes the denominator smaller); the authors' code divides by 1 + K max(0, p - l_p). Division
alone moves a negative reward towards zero, so an off-manifold transition would look better than an on-manifold
one; `penalised_reward` multiplies negative rewards instead, so the result is never above the raw reward and falls
as p grows, for both signs.

The paper's sensitivity statistic is the variance of the predicted next states s' = s_pert + delta(s_pert). That
statistic carries the perturbation itself (sigma^2 per dimension): an identity model scores sigma^2 and the
thresholds calibrated on real data sit just above that floor, so the test would mostly measure the noise. The
default statistic ("delta") is the variance of the predicted change alone, which is 0 for an identity model and
otherwise the model's own sensitivity; "next_state" keeps the literal one (docs/morebrac.md).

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
    """1 + K max(0, p - l_p): 1 while p <= l_p, growing linearly with p past it."""
    return 1.0 + k_pen * jnp.maximum(0.0, p - l_p)


def reward_penalty_factor(p: jax.Array, k_pen: float, l_p: float) -> jax.Array:
    """1 / penalty_growth: 1 while p <= l_p, smaller the further past it (the attenuation of a positive reward; a
    negative one is multiplied by the growth instead, see `penalised_reward`)."""
    return 1.0 / penalty_growth(p, k_pen, l_p)


def penalised_reward(rewards: jax.Array, p: jax.Array, k_pen: float, l_p: float) -> jax.Array:
    """R / g for R >= 0, R * g for R < 0, g = penalty_growth: never above R, and non-increasing in p for either
    sign; R itself while p <= l_p."""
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
    """("quantile", q) for "q0.95", ("absolute", x) for a finite number or numeric string; anything else (q1.5,
    banana, qbanana, nan) is a ValueError saying what a threshold may be. Configs parse theirs when they are
    loaded (MoReBRACParams.validate), before any training."""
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
