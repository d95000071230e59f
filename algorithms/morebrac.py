"""MoReBRAC: ReBRAC trained on real offline data plus vetted synthetic transitions from a frozen world model.

    python algorithms/morebrac.py --config configs/walker2d_medium.yaml [--morebrac.use_prb false]

Stage 1 trains (or reuses from its cache) the world model of the config's `world_model` section. Stage 2, this
script, trains ReBRAC's actor-critic on batches of offline, synthetic and salient rows (the paper's prioritised
replay buffer, sampled uniformly here) after W offline-only warm-up updates, with a synthesis round every N updates
inside the same jitted scan. The live reset rollouts are part of the training state, so a checkpoint keeps them.
The buffer, the rollouts and the ablation flags are described in docs/morebrac.md.
"""

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from algorithms.rebrac import (
    REBRAC_CORL_KEYS,
    REBRAC_RETIRED,
    REBRAC_SWEEPABLE,
    ActorCritic,
    ReBRACParams,
    ReBRACState,
    check_multiple,
    make_epoch,
)
from offrl.cli import run_main, warn
from offrl.config import FieldError
from offrl.datasets import StateNormalizer, Transitions, load_arrays
from offrl.envs import EnvSpec, normalized_score
from offrl.replay import RingBuffer, sample_uniform
from offrl.run_dir import load_config
from offrl.sweep import Sweep, member_arrays, setting_folder, settings, with_values
from offrl.train_config import TrainConfig, at_least, in_range, one_of
from offrl.training import Algorithm, check_state_memory, load_training_data, train
from world_model.dynamics import DynamicsSpec
from world_model.rollouts import (
    ROLLOUT_STARTS,
    PolicyView,
    Rollouts,
    RolloutSettings,
    Simulator,
    VettingSwitches,
    age_labels,
    calibration_statistics,
    synthesize,
)
from world_model.sequences import Trajectories, make_trajectories, trajectory_arrays
from world_model.train import WorldModelConfig, dynamics_spec, world_model_for
from world_model.vetting import SENSITIVITY_SCOPES, SENSITIVITY_STATISTICS, Thresholds, calibrate, parse_threshold


@dataclass
class MoReBRACParams:
    warmup_updates: int = 100_000  # W: offline-only updates first (a multiple of updates_per_epoch)
    synth_every: int = 1000  # N: updates between synthesis rounds
    rollouts: int = 10_000  # B: rollouts advanced per synthesis round
    rollout_length: int = 5  # H: steps each advances per round
    rollout_start: str = "reset"  # "reset": trajectories from episode starts; "window": H-step real-window branches
    exploration_noise: float = 0.1  # std of Gaussian noise on the policy's rollout actions
    synthetic_capacity: int = 1_000_000
    salient_capacity: int = 100_000
    salient_quantile: float = 0.1  # top and bottom 10 % of a round's accepted rewards are salient
    offline_fraction: float = 0.6
    synthetic_fraction: float = 0.3
    salient_fraction: float = 0.1
    E_t: str = "q0.95"  # manifold threshold on p(s, a): a number or a quantile over real pairs
    E_max: str = "q0.99"  # truncation threshold
    keep_falls: bool = False  # a candidate predicted terminal (a fall) is exempt from E_t and E_max
    done_at_truncation: bool = False  # the last kept transition before a truncation gets done = 1 (authors' code)
    # Another draw of the rollouts' randomness (starts, action noise, dropout, perturbations) on the same seed: the
    # offline updates and batch keys stay the seed's, so a paired comparison can tell a setting from its draw.
    synthesis_draw: int = 0  # 0: the seed's own draw
    S_t: str = "q0.95"  # sensitivity threshold (variance of the predictions under perturbed inputs)
    sensitivity_statistic: str = "delta"  # variance of the predicted change; "next_state": of s' (the paper's)
    sensitivity_scope: str = "window"  # perturb the whole window ("window") or the current (s, a) only ("last")
    D_t: str = "q0.95"  # MC-dropout threshold (std of next-state predictions)
    l_p: str = "q0.5"  # penalty onset
    K_pen: float = 1.0  # K: penalty strength
    perturbations: int = 10
    perturbation_sigma: float = 0.01
    perturbation_batch: int = 5  # perturbations computed at once (0: all): memory only, the statistic is the same
    mc_passes: int = 3
    calibration_windows: int = 10_000
    use_vae: bool = True
    use_mc_dropout: bool = True
    use_sensitivity: bool = True
    use_reward_penalty: bool = True
    # The paper's "PRB" (its ablation's name, kept so configs and run folders read the same): the salient part, a
    # FIFO ring of each round's top and bottom `salient_quantile` rewards, sampled uniformly (no priorities);
    # false gives its share of every batch to the synthetic part.
    use_prb: bool = True
    hybrid_sampling: bool = True

    def validate(self) -> None:
        """Checks of the section alone; MoReBRACConfig.validate checks the schedule."""
        for name in THRESHOLD_FIELDS:
            try:
                parse_threshold(getattr(self, name))
            except ValueError as error:
                raise FieldError(name, f"= {getattr(self, name)!r} is not a threshold: "
                                       f"{str(error).split(': ', 1)[1]}") from None
        for name, (kind, x) in {name: parse_threshold(getattr(self, name)) for name in NONNEGATIVE}.items():
            if kind == "absolute" and x < 0:
                raise FieldError(name, f"= {x:g} {NONNEGATIVE[name]}, which is never negative; use a number of 0 "
                                       f"or more or a quantile such as q0.95")
        (e_t_kind, e_t), (e_max_kind, e_max) = parse_threshold(self.E_t), parse_threshold(self.E_max)
        if e_t_kind == e_max_kind == "absolute" and e_max < e_t:
            raise FieldError("E_max", f"= {e_max:g} is below E_t = {e_t:g}: a step with p above E_max ends its "
                                      f"rollout and is dropped, so E_t would never act; set E_max >= E_t")
        one_of(self, "sensitivity_statistic", SENSITIVITY_STATISTICS)
        one_of(self, "sensitivity_scope", SENSITIVITY_SCOPES)
        one_of(self, "rollout_start", ROLLOUT_STARTS)
        for name in ("synth_every", "rollouts", "rollout_length", "synthetic_capacity", "salient_capacity",
                     "perturbations", "mc_passes", "calibration_windows"):
            at_least(self, name, 1)
        for name in ("warmup_updates", "exploration_noise", "K_pen", "perturbation_sigma", "perturbation_batch",
                     "synthesis_draw"):
            at_least(self, name, 0)
        in_range(self, "salient_quantile", 0, 0.5, low_open=True)
        for name in ("offline_fraction", "synthetic_fraction", "salient_fraction"):
            in_range(self, name, 0, 1)
        total = self.offline_fraction + self.synthetic_fraction + self.salient_fraction
        if abs(total - 1.0) > 1e-6:
            raise FieldError("offline_fraction", f"+ synthetic_fraction + salient_fraction must be 1, got {total:g}")


THRESHOLD_FIELDS = ("E_t", "E_max", "S_t", "D_t", "l_p")
# The thresholds on statistics that are never negative, and what a negative number would do.
NONNEGATIVE = {"E_t": "would reject every candidate: it bounds p(s, a), a squared error plus a KL",
               "E_max": "would end every rollout at its first step: it bounds p(s, a), a squared error plus a KL",
               "S_t": "would reject every candidate: it bounds a variance",
               "D_t": "would reject every candidate: it bounds a standard deviation"}


def threshold_order_warning(p: "MoReBRACParams") -> str:
    """The warning (or '') for E_max's quantile below E_t's: known before stage 1, as both calibrate on p."""
    (e_t_kind, e_t), (e_max_kind, e_max) = parse_threshold(p.E_t), parse_threshold(p.E_max)
    if e_t_kind == e_max_kind == "quantile" and e_max < e_t:
        return (f"morebrac.E_max = {p.E_max} is a lower quantile than morebrac.E_t = {p.E_t}: a step with p above "
                f"E_max ends its rollout and is dropped, so E_t will never act")
    return ""


@dataclass
class MoReBRACConfig(TrainConfig):
    algorithm: ClassVar[str] = "morebrac"  # what its run folders hold (run.json)
    corl_hints: ClassVar[dict] = REBRAC_CORL_KEYS  # CORL's ReBRAC flags name this `rebrac` section's fields
    retired_fields: ClassVar[dict[str, str]] = REBRAC_RETIRED
    resume_overrides: ClassVar[tuple[str, ...]] = ("morebrac.perturbation_batch",)  # memory, not what is trained
    # thresholds are calibrated per setting and read as per-member arrays (`member_sweep`)
    sweepable: ClassVar[tuple[str, ...]] = REBRAC_SWEEPABLE + tuple(f"morebrac.{name}" for name in (
        "exploration_noise", "salient_quantile", "K_pen", "perturbation_sigma", *THRESHOLD_FIELDS))
    sweep_refusals: ClassVar[dict[str, str]] = {
        "world_model": "the world model is trained (stage 1) once, before the members train",
        **{f"morebrac.{name}": "the batch fractions set the row counts of every batch (shapes)"
           for name in ("offline_fraction", "synthetic_fraction", "salient_fraction")}}
    normalize_states: bool = False  # raw states, as ReBRAC's (the world model normalises its own)
    rebrac: ReBRACParams = field(default_factory=ReBRACParams)
    morebrac: MoReBRACParams = field(default_factory=MoReBRACParams)
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)

    def validate(self) -> None:
        super().validate()
        check_schedule_fits(self, self.morebrac, "morebrac", self.rebrac, "rebrac")


class MoReBRACData(NamedTuple):
    """Everything the jitted epoch reads, passed as one unbatched argument shared by all seeds."""

    offline: Transitions  # in the policy's state normalisation
    trajectories: Trajectories  # in the world model's normalisation, for rollout starts
    simulator: Simulator


class MoReBRACState(NamedTuple):
    agent: ReBRACState
    synthetic: RingBuffer
    salient: RingBuffer
    rollouts: Rollouts  # the live rollouts of reset starts (none for window starts)


def check_schedule_fits(config: TrainConfig, hparams: MoReBRACParams, section: str, agent_hparams,
                        agent_section: str) -> None:
    """The stage-2 schedule's multiples, checked at load time so that a bad config fails before stage 1.
    `hparams` is the config section named `section` (morebrac, or MORE's more), `agent_hparams` the actor-critic's
    section named `agent_section` (rebrac, or MORE's td3_bc): the names are what the errors call the fields."""
    check_multiple(config, agent_section)
    if config.updates_per_epoch % hparams.synth_every:
        raise FieldError("updates_per_epoch", f"must be a multiple of {section}.synth_every ({hparams.synth_every}), "
                                              f"got {config.updates_per_epoch}")
    if hparams.synth_every % agent_hparams.policy_freq:
        raise FieldError(f"{section}.synth_every", f"must be a multiple of {agent_section}.policy_freq "
                                                   f"({agent_hparams.policy_freq}), got {hparams.synth_every}")
    if hparams.warmup_updates % config.updates_per_epoch:
        raise FieldError(f"{section}.warmup_updates", f"must be a multiple of updates_per_epoch "
                                                      f"({config.updates_per_epoch}): warm-up epochs and hybrid "
                                                      f"epochs are separate programs; got {hparams.warmup_updates}")


def batch_counts(p: MoReBRACParams, batch_size: int) -> tuple[int, int, int]:
    """Exact (offline, synthetic, salient) rows per batch (the fractions sum to 1); without the PRB, salient's
    share goes to synthetic."""
    offline = round(batch_size * p.offline_fraction)
    salient = round(batch_size * p.salient_fraction) if p.use_prb else 0
    return offline, batch_size - offline - salient, salient


def sample_or_offline(key, buffer: RingBuffer, data: Transitions, shape) -> Transitions:
    """Rows of `buffer`, or offline rows while it is still empty (its share of the batch must hold data)."""
    k_buf, k_off = jax.random.split(key)
    from_buffer, from_data = buffer.sample(k_buf, shape), sample_uniform(k_off, data, shape)
    return jax.tree.map(lambda b, d: jnp.where(buffer.fill > 0, b, d), from_buffer, from_data)


def hybrid_batches(key, data: Transitions, state: MoReBRACState, p: MoReBRACParams, groups: int,
                   batch_size: int) -> Transitions:
    """[groups, batch] transitions with the configured composition."""
    n_off, n_syn, n_sal = batch_counts(p, batch_size)
    k_off, k_syn, k_sal = jax.random.split(key, 3)
    parts = [sample_uniform(k_off, data, (groups, n_off)),
             sample_or_offline(k_syn, state.synthetic, data, (groups, n_syn))]
    if n_sal:
        parts.append(sample_or_offline(k_sal, state.salient, data, (groups, n_sal)))
    return jax.tree.map(lambda *x: jnp.concatenate(x, axis=1), *parts)


def uniform_batches(key, data: Transitions, state: MoReBRACState, groups: int, batch_size: int) -> Transitions:
    """[groups, batch] transitions uniform over offline and synthetic rows together (no hybrid sampling)."""
    n_off = data.rewards.shape[0]
    # one index over the offline rows followed by the synthetic buffer's filled rows
    row = jax.random.randint(key, (groups, batch_size), 0, n_off + state.synthetic.fill)
    off = jax.tree.map(lambda x: x[jnp.minimum(row, n_off - 1)], data)
    syn = jax.tree.map(lambda x: x[jnp.clip(row - n_off, 0, state.synthetic.capacity - 1)], state.synthetic.data)
    is_offline = row < n_off
    return jax.tree.map(lambda a, b: jnp.where(is_offline.reshape(row.shape + (1,) * (a.ndim - 2)), a, b), off, syn)


def salient_mask(rewards: jax.Array, accepted: jax.Array, quantile: float) -> jax.Array:
    """Accepted transitions whose reward is in the top or bottom `quantile` of this round's accepted rewards."""
    masked = jnp.where(accepted, rewards, jnp.nan)
    high, low = jnp.nanquantile(masked, 1.0 - quantile), jnp.nanquantile(masked, quantile)
    return accepted & ((rewards >= high) | (rewards <= low))


def vetting_switches(p: MoReBRACParams, every_check: bool = False) -> VettingSwitches:
    """The vetting of `p`; `every_check` turns all checks on (for threshold calibration)."""
    on = lambda flag: every_check or flag
    return VettingSwitches(on(p.use_vae), on(p.use_sensitivity), on(p.use_mc_dropout),
                           on(p.use_vae and p.use_reward_penalty), p.perturbations, p.perturbation_sigma,
                           p.mc_passes, p.K_pen, p.sensitivity_statistic, p.sensitivity_scope,
                           p.perturbation_batch)


def rollout_settings(p: MoReBRACParams, thresholds: Thresholds, env: EnvSpec) -> RolloutSettings:
    """A synthesis round's settings; reset trajectories end at the environment's time limit at the latest."""
    return RolloutSettings(p.rollouts, p.rollout_length, p.exploration_noise, thresholds, vetting_switches(p),
                           p.rollout_start, env.max_episode_steps, p.keep_falls, p.done_at_truncation)


def synthesis_metrics(stats: dict, state: MoReBRACState, env: EnvSpec, settings: RolloutSettings,
                      rounds: int) -> dict:
    """An epoch's synthesis metrics from its `rounds` rounds' stats (`synthesize`'s, stacked): filter pass rates,
    buffer fills, the trajectories that ended, and the same rates per trajectory age."""
    per_age = {k.removesuffix("_per_age"): v.sum(0) for k, v in stats.items() if k.endswith("_per_age")}
    totals = {k: v.sum() for k, v in stats.items() if not k.endswith("_per_age")}
    candidates = jnp.maximum(totals["candidates"], 1)
    accepted = jnp.maximum(totals["accepted"], 1)
    finished = jnp.maximum(totals["finished"], 1)
    mean_return = totals["finished_return"] / finished
    metrics = {
        "synth/acceptance_rate": totals["accepted"] / candidates,
        "synth/manifold_pass_rate": totals["pass_manifold"] / candidates,
        "synth/sensitivity_pass_rate": totals["pass_sensitivity"] / candidates,
        "synth/mc_dropout_pass_rate": totals["pass_mc"] / candidates,
        "synth/truncation_rate": totals["truncated"] / candidates,
        "synth/mean_penalty_factor": totals["penalty_sum"] / accepted,
        "synth/mean_neg_elbo_accepted": totals["p_sum"] / accepted,
        "synth/candidates": totals["candidates"].astype(jnp.float32),
        "synth/synthetic_fill": state.synthetic.fill.astype(jnp.float32),
        "synth/salient_fill": state.salient.fill.astype(jnp.float32),
        # trajectories that ended in this epoch's rounds
        "synth/finished_trajectories": totals["finished"].astype(jnp.float32),
        "synth/terminal_share": totals["finished_terminal"] / finished,
        "synth/terminal_acceptance_rate": totals["finished_terminal_accepted"]
        / jnp.maximum(totals["finished_terminal"], 1),
        "synth/mean_trajectory_length": totals["finished_length"] / finished,
        "synth/mean_model_return": mean_return,  # 0 (as the length) in an epoch where none ended
        "synth/mean_model_score": jnp.where(totals["finished"] > 0, normalized_score(env, mean_return), 0.0),
        "synth/live_mean_age": totals["live_age_sum"] / (max(settings.live_rollouts, 1) * rounds),
    }
    for b, label in enumerate(age_labels(settings.age_limit)):  # per age: thresholds were calibrated on real windows
        seen = per_age["candidates"][b]
        metrics[f"synth/age{label}_candidates"] = seen.astype(jnp.float32)
        for stat, rate in (("accepted", "acceptance"), ("pass_manifold", "manifold_pass"),
                           ("pass_sensitivity", "sensitivity_pass"), ("pass_mc", "mc_dropout_pass"),
                           ("truncated", "truncation")):
            metrics[f"synth/age{label}_{rate}_rate"] = per_age[stat][b] / jnp.maximum(seen, 1)
    return metrics


def make_morebrac(config: MoReBRACConfig, env: EnvSpec, thresholds: Thresholds, normalizer: StateNormalizer, *,
                  actor_critic: ActorCritic | None = None, hparams: MoReBRACParams | None = None,
                  name: str = "morebrac", dynamics: DynamicsSpec | None = None) -> Algorithm:
    """MoReBRAC's algorithm, whose epochs read a `MoReBRACData`. MORE passes its own `actor_critic` and `hparams`
    (the config section named `name`; default `config.morebrac`). `dynamics` (the live rollouts' shapes) defaults
    to the config's `world_model` section's."""
    hparams = hparams or config.morebrac
    obs_dim, action_dim = env.obs_dim, env.action_dim
    actor_critic = actor_critic or ActorCritic.create(config.rebrac, action_dim)
    agent_hparams = actor_critic.p  # ReBRAC's section (MORE: TD3+BC's): batch size, policy_freq
    settings = rollout_settings(hparams, thresholds, env)
    dynamics = dynamics or dynamics_spec(config.world_model, obs_dim, action_dim)
    policy = PolicyView(actor_critic.actor.apply, jnp.asarray(normalizer.mean), jnp.asarray(normalizer.std))
    # checked at load already; a caller may pass other hparams
    check_schedule_fits(config, hparams, name, agent_hparams, actor_critic.section)
    offline_epoch = make_epoch(actor_critic, config.updates_per_epoch, config.scan_unroll)
    rounds = config.updates_per_epoch // hparams.synth_every

    def init(key):
        return MoReBRACState(actor_critic.init(key, obs_dim, action_dim),
                             RingBuffer.empty(hparams.synthetic_capacity, obs_dim, action_dim),
                             RingBuffer.empty(hparams.salient_capacity, obs_dim, action_dim),
                             Rollouts.fresh(dynamics, settings.live_rollouts))

    def warmup_epoch(state: MoReBRACState, data: MoReBRACData):
        agent, info = offline_epoch(state.agent, data.offline)
        return state._replace(agent=agent), info

    def synthesis_round(state: MoReBRACState, data: MoReBRACData, key):
        batch, rollouts = synthesize(data.simulator, data.trajectories, policy, state.agent.actor.params, key,
                                     settings, state.rollouts)
        synthetic = state.synthetic.add(batch.transitions, batch.valid)
        salient = state.salient
        if hparams.use_prb and hparams.hybrid_sampling:
            salient = salient.add(batch.transitions,
                                  salient_mask(batch.transitions.rewards, batch.valid, hparams.salient_quantile))
        return state._replace(synthetic=synthetic, salient=salient, rollouts=rollouts), batch.stats

    def hybrid_epoch(state: MoReBRACState, data: MoReBRACData):
        groups = hparams.synth_every // agent_hparams.policy_freq
        rows = groups * agent_hparams.policy_freq

        def chunk(state, _):
            agent = state.agent
            key, k_synth, k_batch = round_keys(agent.key, hparams.synthesis_draw)
            state, stats = synthesis_round(state._replace(agent=agent._replace(key=key)), data, k_synth)
            if hparams.hybrid_sampling:
                batches = hybrid_batches(k_batch, data.offline, state, hparams, rows, agent_hparams.batch_size)
            else:
                batches = uniform_batches(k_batch, data.offline, state, rows, agent_hparams.batch_size)
            batches = jax.tree.map(lambda x: x.reshape(groups, agent_hparams.policy_freq, *x.shape[1:]), batches)
            agent, info = jax.lax.scan(actor_critic.update_group, state.agent, batches, unroll=config.scan_unroll)
            return state._replace(agent=agent), (jax.tree.map(jnp.mean, info), stats)

        state, (info, stats) = jax.lax.scan(chunk, state, length=rounds)
        return state, {**jax.tree.map(jnp.mean, info), **synthesis_metrics(stats, state, env, settings, rounds)}

    warmup_epochs = hparams.warmup_updates // config.updates_per_epoch if hparams.hybrid_sampling else 0
    return Algorithm(name=name, init=init, epoch=hybrid_epoch,
                     policy_params=lambda state: state.agent.actor.params, act=actor_critic.actor.apply,
                     warmup_epoch=warmup_epoch, warmup_epochs=warmup_epochs)


def round_keys(key, synthesis_draw: int = 0):
    """(the agent's next key, the synthesis round's key, the batches' key) of one round; a nonzero draw changes only
    the round's, so the agent's key chain, and with it the offline updates' keys, stays the seed's."""
    key, k_synth, k_batch = jax.random.split(key, 3)
    if synthesis_draw:
        k_synth = jax.random.fold_in(k_synth, synthesis_draw)
    return key, k_synth, k_batch


def calibrate_thresholds(p: MoReBRACParams, wm_spec, wm, traj, seed: int,
                         cache: dict | None = None) -> tuple[Thresholds, dict]:
    """Quantile thresholds resolved on real windows of the training dataset; `cache` keeps each vetting's stats."""
    switches = vetting_switches(p, every_check=True)
    cache = {} if cache is None else cache
    if (switches, p.calibration_windows) not in cache:
        stats = jax.jit(lambda wm, traj, k: calibration_statistics(wm_spec, wm, traj, k, switches,
                                                                   p.calibration_windows))(
            wm, traj, jax.random.PRNGKey(seed))  # arrays as arguments: closed over, jit would embed them as constants
        cache[(switches, p.calibration_windows)] = jax.device_get(stats)
    stats = cache[(switches, p.calibration_windows)]
    thresholds = Thresholds(calibrate(p.E_t, stats["p"]), calibrate(p.E_max, stats["p"]),
                            calibrate(p.S_t, stats["sensitivity"]), calibrate(p.D_t, stats["mc_std"]),
                            calibrate(p.l_p, stats["p"]))
    summary = {k: float(v) for k, v in thresholds._asdict().items()}
    print("vetting thresholds: " + ", ".join(f"{k} = {v:.4g} ({getattr(p, k)})" for k, v in summary.items()))
    for warning in threshold_warnings(thresholds, stats, p):
        warn(warning)
    return thresholds, summary


def threshold_warnings(thresholds: Thresholds, stats: dict, p: MoReBRACParams) -> list[str]:
    """Warnings for thresholds that pass no real window (E_max: truncate every one), which no error would show."""
    passes = {"E_t": (stats["p"], p.use_vae), "S_t": (stats["sensitivity"], p.use_sensitivity),
              "D_t": (stats["mc_std"], p.use_mc_dropout)}
    out = []
    for name, (values, on) in passes.items():
        share = float(np.mean(np.asarray(values) <= getattr(thresholds, name)))
        if on and share == 0.0:
            out.append(f"morebrac.{name} = {getattr(p, name)} ({getattr(thresholds, name):.4g}) passes none of the "
                       f"{len(values)} real windows it was checked on, so it will reject every synthetic candidate; "
                       f"a quantile such as q0.95 sits inside the data's range")
    if p.use_vae and float(np.mean(np.asarray(stats["p"]) > thresholds.E_max)) == 1.0:
        out.append(f"morebrac.E_max = {p.E_max} ({thresholds.E_max:.4g}) truncates every real window it was checked "
                   f"on, so every rollout will end at its first step")
    if p.use_vae and thresholds.E_max < thresholds.E_t and not threshold_order_warning(p):  # else warned before
        out.append(f"morebrac.E_max = {p.E_max} ({thresholds.E_max:.4g}) is below morebrac.E_t = {p.E_t} "
                   f"({thresholds.E_t:.4g}): a step with p above E_max ends its rollout and is dropped, so E_t "
                   f"will never act")
    return out


def member_sweep(config: MoReBRACConfig, env: EnvSpec, normalizer: StateNormalizer,
                 thresholds: list[Thresholds], dynamics: DynamicsSpec | None = None) -> Sweep:
    """The sweep of `config.sweep`: each setting's thresholds and swept numbers as per-member traced arrays."""
    grid = settings(config)
    per_member = np.repeat(np.array(thresholds, np.float32), config.num_seeds, axis=0)  # [members, 5]
    values = {"fields": member_arrays(config, grid), "thresholds": Thresholds(*per_member.T)}

    def build(v):
        return make_morebrac(with_values(config, v["fields"]), env, Thresholds(*v["thresholds"]), normalizer,
                             dynamics=dynamics)

    return Sweep(grid, values, build)


def run(config: TrainConfig, wm_cfg: WorldModelConfig, hparams: MoReBRACParams,
        make_actor_critic: Callable[[int], ActorCritic], name: str) -> dict:
    """Stage 1 (cached), threshold calibration, then stage 2; a sweep (MoReBRAC's only) calibrates each setting."""
    # read once: the transitions, the calibration windows, and the world model's data if it is one of its files
    loaded = load_arrays(config.dataset, config.dataset_path, config.env)
    dataset, normalizer, offline = load_training_data(config, loaded)
    # What can be known to fail before stage 1 (minutes to hours) is said before it: the state's memory (its
    # shapes do not depend on the thresholds), and thresholds in an order that leaves one of them without effect.
    provisional = make_morebrac(config, dataset.spec, Thresholds(0.0, 0.0, 0.0, 0.0, 0.0), normalizer,
                                actor_critic=make_actor_critic(dataset.spec.action_dim), hparams=hparams, name=name,
                                dynamics=dynamics_spec(wm_cfg, dataset.spec.obs_dim, dataset.spec.action_dim))
    check_state_memory(config, provisional.init, config.num_seeds * (len(settings(config)) if config.sweep else 1))
    for setting in settings(config) if config.sweep else [{}]:
        warning = threshold_order_warning(with_values(config, setting).morebrac if setting else hparams)
        if warning:
            warn(warning)
    wm, wm_spec, report, folder = world_model_for(config, wm_cfg, loaded=loaded)
    print(f"world model R^2 per horizon step: states {np.round(report['r2_state'], 3).tolist()}, "
          f"rewards {np.round(report['r2_reward'], 3).tolist()} ({folder})")
    traj = make_trajectories(trajectory_arrays(loaded[0]), np.asarray(wm.state_mean), np.asarray(wm.state_std))
    cache = {}
    thresholds, summary = calibrate_thresholds(hparams, wm_spec, wm, traj, config.seed, cache)
    algorithm = make_morebrac(config, dataset.spec, thresholds, normalizer,
                              actor_critic=make_actor_critic(dataset.spec.action_dim), hparams=hparams, name=name,
                              dynamics=wm_spec.dynamics)
    data = MoReBRACData(offline, traj, Simulator(wm_spec, dataset.spec, wm))
    extra = {"world_model": {"folder": str(folder), "r2_state": report["r2_state"],
                             "r2_reward": report["r2_reward"]}, "thresholds": summary}
    sweep = None
    if config.sweep:
        per_setting = []
        for i, setting in enumerate(settings(config)):
            print(f"setting {setting_folder(i, setting)}: ", end="")
            per_setting.append(calibrate_thresholds(with_values(config, setting).morebrac, wm_spec, wm, traj,
                                                    config.seed, cache))
        sweep = member_sweep(config, dataset.spec, normalizer, [t for t, _ in per_setting], wm_spec.dynamics)
        sweep = sweep._replace(extras=[{"thresholds": s} for _, s in per_setting])
    return train(config, algorithm, dataset, normalizer, data, extra_outputs=extra, sweep=sweep)


def main(argv=None) -> dict:
    config = load_config(MoReBRACConfig, ("rebrac", "morebrac", "world_model"), argv)
    return run(config, config.world_model, config.morebrac, partial(ActorCritic.create, config.rebrac), "morebrac")


if __name__ == "__main__":
    run_main(main)
