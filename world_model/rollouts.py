"""Stage 2: synthetic rollouts of the current policy in the frozen world model, vetted step by step.

`synthesize` starts B rollouts from real dataset windows and steps them H times in a `Simulator` (the frozen world
model and the environment it stands for), as its `RolloutSettings` say. At every step the policy acts
(with Gaussian exploration noise, clipped), the model predicts, and the candidate transition is vetted
(`world_model.vetting`). A rollout stops for good when the VAE score passes E_max (truncation), when the
predicted state is terminal by the environment's own rule (hopper, walker2d), or when a prediction is not finite.
Everything is one jitted, fixed-shape computation: a [B * H] batch of transitions with a validity mask and
per-filter counts; no host round trips.

States cross two normalisations: the world model's (over all its training datasets) inside the model, the
policy's (its own dataset's) for actions and for the transitions handed to the agent.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp

from offrl.datasets import Transitions
from offrl.envs import EnvSpec, terminated
from world_model.dynamics import decode, shift_window, zero_hidden
from world_model.model import WorldModel, WorldModelSpec, score
from world_model.sequences import Trajectories, gather_windows
from world_model.vetting import (
    SENSITIVITY_SCOPES,
    SENSITIVITY_STATISTICS,
    Thresholds,
    manifold_masks,
    penalised_reward,
    perturb,
    reward_penalty_factor,
    spread,
)


@dataclass(frozen=True)
class VettingSwitches:
    """The paper's ablations: each False removes that part (and its cost) from the computation."""

    vae: bool = True  # manifold filter, truncation at E_max (the penalty needs the VAE too)
    sensitivity: bool = True
    mc_dropout: bool = True
    reward_penalty: bool = True
    perturbations: int = 10  # K
    perturbation_sigma: float = 0.01  # in world-model-normalised units
    mc_passes: int = 3  # k_mc
    penalty_k: float = 1.0  # K_pen
    sensitivity_statistic: str = "delta"  # variance of the predicted change, or "next_state" (the paper's words)
    sensitivity_scope: str = "window"  # perturb every real window position, or "last" (the current (s, a) only)

    def __post_init__(self):
        if self.sensitivity_statistic not in SENSITIVITY_STATISTICS:
            raise ValueError(f"sensitivity statistic must be one of {SENSITIVITY_STATISTICS}, "
                             f"got {self.sensitivity_statistic!r}")
        if self.sensitivity_scope not in SENSITIVITY_SCOPES:
            raise ValueError(f"sensitivity scope must be one of {SENSITIVITY_SCOPES}, got {self.sensitivity_scope!r}")


@dataclass(frozen=True)
class RolloutSettings:
    """How a synthesis round rolls out and vets: hashable (a static value, closed over by jitted code) while the
    thresholds are numbers; built inside a jitted function, its thresholds may be traced arrays."""

    num_rollouts: int  # B
    horizon: int  # H: steps per rollout
    noise: float  # std of the Gaussian noise on the policy's actions (then clipped to [-1, 1])
    thresholds: Thresholds
    switches: VettingSwitches = VettingSwitches()


@flax.struct.dataclass
class Simulator:
    """The frozen simulator: a trained world model with its static spec, and the environment it stands for (whose
    termination rule ends rollouts). A pytree whose leaves are the model's arrays (spec and env are part of its
    structure), so jitted functions take it as an argument and do not embed the model as constants."""

    spec: WorldModelSpec = flax.struct.field(pytree_node=False)
    env: EnvSpec = flax.struct.field(pytree_node=False)
    world_model: WorldModel


class SyntheticBatch(NamedTuple):
    transitions: Transitions  # [B * H], in the policy's normalised space
    valid: jax.Array  # [B * H] bool: accepted by every active filter
    stats: dict  # counts of candidates and of each filter's passes, sums for means


class PolicyView(NamedTuple):
    """How the rollout calls the agent: act(params, policy-normalised states) and the policy's normaliser."""

    act: Callable
    mean: jax.Array
    std: jax.Array


def candidate_statistics(spec: WorldModelSpec, wm: WorldModel, states, actions, pad, hidden, key,
                         switches: VettingSwitches):
    """The deterministic prediction and the vetting statistics of candidates whose windows end at (s_t, a_t)."""
    model = spec.dynamics_net
    params = wm.dynamics_params
    carries = model.apply(params, states, actions, pad, method=model.prefix)
    last = lambda c, s, a: model.apply(params, c, s, a, pad[..., -1], method=model.last)
    enc = last(carries, states[..., -1, :], actions[..., -1, :])
    refine = lambda e, h, k: model.apply(params, h, e, k is None, method=model.refine,
                                         rngs={} if k is None else {"dropout": k})
    pred = refine(enc, hidden, None)
    next_state, reward = decode(wm.stats, states[..., -1, :], pred)
    out = {"pred": pred, "next_state": next_state, "reward": reward}
    k_sens, k_mc = jax.random.split(key)
    if switches.vae:
        out["p"] = score(spec, wm, states[..., -1, :], actions[..., -1, :])
    if switches.sensitivity:
        out["sensitivity"] = sensitivity(spec, wm, states, actions, pad, hidden, carries, k_sens, switches)
    if switches.mc_dropout:
        keys = jax.random.split(k_mc, switches.mc_passes)
        preds = jax.vmap(lambda k: decode(wm.stats, states[..., -1, :], refine(enc, hidden, k))[0])(keys)
        out["mc_std"] = spread(preds)[1]
    return out


def sensitivity(spec: WorldModelSpec, wm: WorldModel, states, actions, pad, hidden, carries, key,
                switches: VettingSwitches) -> jax.Array:
    """The sensitivity statistic of candidates: the variance over K perturbed inputs of the predicted change
    (next state minus the perturbed current state) or of the predicted next state, averaged over dimensions.

    Scope "window" perturbs the states and actions of every real position of the window (padding stays as it is)
    and re-runs the whole encoder per perturbation; "last" perturbs only the current state and action and reuses
    the carries of the first n - 1 positions (`carries`)."""
    model, params = spec.dynamics_net, wm.dynamics_params
    k, sigma = switches.perturbations, switches.perturbation_sigma
    k_s, k_a = jax.random.split(key)
    if switches.sensitivity_scope == "window":
        real = (1.0 - pad)[..., None]
        s_pert = states[None] + real * (perturb(k_s, states, k, sigma) - states[None])
        a_pert = actions[None] + real * (perturb(k_a, actions, k, sigma) - actions[None])
        enc = jax.vmap(lambda s, a: model.apply(params, s, a, pad, method=model.encode))(s_pert, a_pert)
        current = s_pert[..., -1, :]
    else:
        current = perturb(k_s, states[..., -1, :], k, sigma)
        a_last = perturb(k_a, actions[..., -1, :], k, sigma)
        enc = jax.vmap(lambda s, a: model.apply(params, carries, s, a, pad[..., -1], method=model.last))(
            current, a_last)
    refine = lambda e: model.apply(params, hidden, e, True, method=model.refine)
    next_states = jax.vmap(lambda e, s: decode(wm.stats, s, refine(e))[0])(enc, current)
    samples = next_states - current if switches.sensitivity_statistic == "delta" else next_states
    return spread(samples)[0]


def synthesize(sim: Simulator, traj: Trajectories, policy: PolicyView, policy_params, key: jax.Array,
               settings: RolloutSettings) -> SyntheticBatch:
    """B = settings.num_rollouts rollouts of settings.horizon steps from uniformly drawn real windows of `traj`."""
    spec, wm, env = sim.spec, sim.world_model, sim.env
    num_rollouts, horizon, noise = settings.num_rollouts, settings.horizon, settings.noise
    thresholds, switches = settings.thresholds, settings.switches
    k_start, k_roll = jax.random.split(key)
    n = spec.dynamics.history
    t = jax.random.randint(k_start, (num_rollouts,), 0, traj.rewards.shape[0])
    states, actions, pad = gather_windows(traj, t, n)

    def act(state_wm, key):
        raw = wm.denormalize(state_wm)
        a = policy.act(policy_params, (raw - policy.mean) / policy.std)
        return jnp.clip(a + noise * jax.random.normal(key, a.shape), -1.0, 1.0)

    k_first, k_roll = jax.random.split(k_roll)
    actions = actions.at[:, -1].set(act(states[:, -1], k_first))
    carry0 = (states, actions, pad, zero_hidden(spec.dynamics, (num_rollouts,)), jnp.ones(num_rollouts, bool))

    def step(carry, key):
        states, actions, pad, hidden, alive = carry
        k_vet, k_act = jax.random.split(key)
        c = candidate_statistics(spec, wm, states, actions, pad, hidden, k_vet, switches)
        next_state, reward = c["next_state"], c["reward"]
        finite = jnp.all(jnp.isfinite(next_state), -1) & jnp.isfinite(reward)
        ok = {"manifold": jnp.ones_like(alive), "sensitivity": jnp.ones_like(alive), "mc": jnp.ones_like(alive)}
        truncate = ~finite
        penalty = jnp.ones_like(reward)
        penalised = reward
        if switches.vae:
            ok["manifold"], too_far = manifold_masks(c["p"], thresholds.E_t, thresholds.E_max)
            truncate = truncate | too_far
            if switches.reward_penalty:
                penalty = reward_penalty_factor(c["p"], switches.penalty_k, thresholds.l_p)
                penalised = penalised_reward(reward, c["p"], switches.penalty_k, thresholds.l_p)
        if switches.sensitivity:
            ok["sensitivity"] = c["sensitivity"] <= thresholds.S_t
        if switches.mc_dropout:
            ok["mc"] = c["mc_std"] <= thresholds.D_t
        accepted = alive & ~truncate & ok["manifold"] & ok["sensitivity"] & ok["mc"]
        next_raw = wm.denormalize(next_state)
        done = terminated(env, next_raw)
        next_action = act(next_state, k_act)
        to_policy = lambda s: (wm.denormalize(s) - policy.mean) / policy.std
        transition = Transitions(to_policy(states[:, -1]), actions[:, -1], penalised,
                                 to_policy(next_state), next_action, done.astype(jnp.float32))
        record = {"candidates": alive, "accepted": accepted, "truncated": alive & truncate,
                  **{f"pass_{k}": alive & v for k, v in ok.items()}}
        sums = {"penalty_sum": jnp.where(accepted, penalty, 0.0), "p_sum": jnp.where(accepted, c.get("p", 0.0), 0.0)}
        new_alive = alive & ~truncate & ~done
        states, actions, pad = shift_window(states, actions, pad, next_state, next_action)
        return (states, actions, pad, c["pred"].hidden, new_alive), (transition, accepted, record, sums)

    _, (transitions, accepted, record, sums) = jax.lax.scan(step, carry0, jax.random.split(k_roll, horizon))
    flat = lambda x: x.reshape(-1, *x.shape[2:])
    stats = {k: v.sum() for k, v in record.items()} | {k: v.sum() for k, v in sums.items()}
    # per rollout step [H]: thresholds are calibrated at step 0 (real windows), so say where the rejections fall
    stats |= {f"{k}_per_step": v.sum(1) for k, v in record.items()}
    return SyntheticBatch(jax.tree.map(flat, transitions), flat(accepted), stats)


def calibration_statistics(spec: WorldModelSpec, wm: WorldModel, traj: Trajectories, key: jax.Array,
                           switches: VettingSwitches, count: int) -> dict:
    """The vetting statistics of `count` real windows with their real actions: what quantile thresholds read."""
    k_rows, k_vet = jax.random.split(key)
    t = jax.random.randint(k_rows, (count,), 0, traj.rewards.shape[0])
    states, actions, pad = gather_windows(traj, t, spec.dynamics.history)
    c = candidate_statistics(spec, wm, states, actions, pad, zero_hidden(spec.dynamics, (count,)), k_vet, switches)
    return {k: c[k] for k in ("p", "sensitivity", "mc_std") if k in c}
