"""MoReBRAC: batch composition, warm-up, synthesis and each ablation flag, and an end-to-end run."""

import json
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from algorithms import morebrac
from algorithms.morebrac import (
    MoReBRACParams,
    MoReBRACState,
    batch_counts,
    hybrid_batches,
    salient_mask,
    uniform_batches,
)
from algorithms.rebrac import ActorCritic, ReBRACParams
from offrl.datasets import StateNormalizer, Transitions, load_dataset
from offrl.envs import env_spec
from offrl.replay import RingBuffer
from offrl.train_config import TrainConfig
from tests.reference import TINY_WORLD_MODEL, windows_at
from world_model.dynamics import zero_hidden
from world_model.rollouts import (
    PolicyView,
    Rollouts,
    RolloutSettings,
    Simulator,
    VettingSwitches,
    age_labels,
    sensitivity,
    synthesize,
)
from world_model.sequences import load_trajectories, make_trajectories
from world_model.train import WorldModelConfig, world_model_for
from world_model.vetting import Thresholds

WM = TINY_WORLD_MODEL  # the world model test_world_model trains too: its programs are compiled once


def marked(n, value, obs_dim=11, act_dim=3):
    """Transitions whose every field holds `value`, so a batch tells where each row came from."""
    f = lambda *s: jnp.full((n, *s), value, jnp.float32)
    return Transitions(f(obs_dim), f(act_dim), f(), f(obs_dim), f(act_dim), f())


@partial(jax.jit, static_argnums=(0, 1, 2))  # jitted, as the batch draws below: a compile per program, not per op
def buffers_with(n_syn, n_sal, capacity=64):
    syn = RingBuffer.empty(capacity, 11, 3).add(marked(n_syn, 1.0), jnp.ones(n_syn, bool))
    sal = RingBuffer.empty(capacity, 11, 3).add(marked(n_sal, 2.0), jnp.ones(n_sal, bool))
    return MoReBRACState(None, syn, sal, None)


def test_hybrid_batches_have_exact_counts():
    p = MoReBRACParams()
    assert batch_counts(p, 1024) == (614, 308, 102)
    state = buffers_with(10, 5)
    rewards = jax.jit(lambda *a: hybrid_batches(*a, p, 2, 1024))(jax.random.PRNGKey(0), marked(100, 0.0), state).rewards
    assert rewards.shape == (2, 1024)
    for row in np.asarray(rewards):
        assert [(row == v).sum() for v in (0.0, 1.0, 2.0)] == [614, 308, 102]


def test_empty_buffers_fall_back_to_offline_rows():
    state = jax.jit(lambda: MoReBRACState(None, RingBuffer.empty(8, 11, 3), RingBuffer.empty(8, 11, 3),
                                           None))()
    rewards = jax.jit(lambda *a: hybrid_batches(*a, MoReBRACParams(), 1, 256))(jax.random.PRNGKey(0),
                                                                                marked(100, 0.0), state).rewards
    assert float(jnp.abs(rewards).max()) == 0.0


def test_no_prb_gives_its_share_to_the_synthetic_buffer():
    p = MoReBRACParams(use_prb=False)
    assert batch_counts(p, 1024) == (614, 410, 0)
    rewards = np.asarray(jax.jit(lambda *a: hybrid_batches(*a, p, 1, 1024))(jax.random.PRNGKey(1), marked(100, 0.0),
                                                                           buffers_with(10, 5)).rewards)
    assert (rewards == 2.0).sum() == 0 and (rewards == 1.0).sum() == 410


def test_no_hybrid_sampling_is_uniform_over_offline_and_synthetic_rows():
    state = buffers_with(60, 5, capacity=64)
    rewards = np.asarray(jax.jit(lambda *a: uniform_batches(*a, 4, 1000))(jax.random.PRNGKey(2), marked(40, 0.0),
                                                                         state).rewards)
    share = (rewards == 1.0).mean()
    assert abs(share - 0.6) < 0.03 and (rewards == 2.0).sum() == 0  # 60 of 100 rows are synthetic


def test_salient_rule_takes_top_and_bottom_rewards():
    rewards = jnp.arange(20.0)
    accepted = jnp.arange(20) % 2 == 0  # accepted rewards 0, 2, ..., 18
    mask = np.asarray(salient_mask(rewards, accepted, 0.1))
    assert np.flatnonzero(mask).tolist() == [0, 18]


@pytest.fixture(scope="module")
def world(hopper_random_file, tmp_path_factory):
    cfg = WorldModelConfig(**WM, dataset_paths=[hopper_random_file],
                           cache_dir=str(tmp_path_factory.mktemp("wm_cache")))
    config = TrainConfig(dataset_path=hopper_random_file, env="hopper")
    wm, spec, _, _ = world_model_for(config, cfg, log=lambda *_: None)
    arrays, _, _ = load_trajectories([("", hopper_random_file)], "hopper")
    traj = make_trajectories(arrays, np.asarray(wm.state_mean), np.asarray(wm.state_std))
    ac = ActorCritic.create(ReBRACParams(hidden_dim=16, num_layers=2), 3)
    params = ac.init(jax.random.PRNGKey(0), 11, 3).actor.params
    obs = load_dataset(dataset_path=hopper_random_file).transitions.observations
    policy = PolicyView(ac.actor.apply, jnp.asarray(obs.mean(0)), jnp.asarray(obs.std(0) + 1e-3))
    return cfg, wm, spec, traj, policy, params


_SYNTHESIS = {}


def run_synthesis(world, switches, thresholds, key=0):
    """One round of window starts with these switches, compiled once per switch setting (thresholds are traced
    arguments)."""
    _, wm, spec, traj, policy, params = world
    if switches not in _SYNTHESIS:
        settings = lambda th: RolloutSettings(64, 3, 0.1, th, switches, start="window")
        _SYNTHESIS[switches] = jax.jit(lambda k, th: synthesize(Simulator(spec, env_spec("hopper"), wm), traj, policy,
                                                                 params, k, settings(th))[0])
    thresholds = Thresholds(*(jnp.float32(x) for x in thresholds))
    return jax.device_get(_SYNTHESIS[switches](jax.random.PRNGKey(key), thresholds))


OPEN = Thresholds(np.inf, np.inf, np.inf, np.inf, np.inf)
NO_CHECKS = VettingSwitches(vae=False, sensitivity=False, mc_dropout=False, reward_penalty=False)


_RESET_ROUNDS = {}


ALL_CHECKS = VettingSwitches()


def reset_rounds(world, model, thresholds, horizons, *, switches=ALL_CHECKS, num_rollouts=32, time_limit=1000,
                 noise=0.1, rollouts=None, key=0, keep_falls=False, done_at_truncation=False):
    """Rounds of reset-start synthesis of `horizons[i]` steps each in `model`, the live rollouts carried from one to
    the next (from `rollouts`, or all fresh); returns [(batch, rollouts after the round)]. One compile per setting:
    the model, thresholds and rollouts are arguments."""
    _, _, spec, traj, policy, params = world
    rollouts = Rollouts.fresh(spec.dynamics, num_rollouts) if rollouts is None else rollouts
    thresholds = Thresholds(*(jnp.float32(x) for x in thresholds))
    out = []
    for i, h in enumerate(horizons):
        setting = (switches, num_rollouts, h, noise, time_limit, keep_falls, done_at_truncation)
        if setting not in _RESET_ROUNDS:
            def round_(model, k, th, r, h=h):
                settings = RolloutSettings(num_rollouts, h, noise, th, switches, "reset", time_limit, keep_falls,
                                           done_at_truncation)
                return synthesize(Simulator(spec, env_spec("hopper"), model), traj, policy, params, k, settings, r)
            _RESET_ROUNDS[setting] = jax.jit(round_)
        batch, rollouts = _RESET_ROUNDS[setting](model, jax.random.PRNGKey(100 * key + i), thresholds, rollouts)
        out.append(jax.device_get((batch, rollouts)))
    return out


def test_synthesis_shapes_and_open_thresholds_accept_all_live_candidates(world):
    out = run_synthesis(world, VettingSwitches(), Thresholds(np.inf, np.inf, np.inf, np.inf, np.inf))
    assert out.transitions.observations.shape == (192, 11) and out.valid.shape == (192,)
    assert out.stats["accepted"] == out.stats["candidates"] > 0
    assert out.stats["truncated"] == 0
    # No penalty while p <= l_p = inf: rewards are the model's own.
    assert out.stats["penalty_sum"] == pytest.approx(out.stats["accepted"])


def test_truncation_at_e_max_stops_rollouts(world):
    out = run_synthesis(world, VettingSwitches(), Thresholds(np.inf, -np.inf, np.inf, np.inf, np.inf))
    assert out.stats["candidates"] == 64 and out.stats["truncated"] == 64 and out.stats["accepted"] == 0


@pytest.fixture(scope="module")
def median_thresholds(world):
    """Thresholds that each reject about half of the real windows; the penalty starts at p's 10th percentile."""
    _, wm, spec, traj, _, _ = world
    from world_model.rollouts import calibration_statistics

    stats = jax.device_get(calibration_statistics(spec, wm, traj, jax.random.PRNGKey(5), VettingSwitches(), 512))
    med = {k: float(np.median(v)) for k, v in stats.items()}
    return Thresholds(med["p"], np.inf, med["sensitivity"], med["mc_std"], float(np.quantile(stats["p"], 0.1)))


@pytest.mark.parametrize("flag,stat", [("vae", "pass_manifold"), ("sensitivity", "pass_sensitivity"),
                                       ("mc_dropout", "pass_mc")])
def test_each_filter_flag_switches_off_only_its_filter(world, median_thresholds, flag, stat):
    thresholds = median_thresholds
    full = run_synthesis(world, VettingSwitches(), thresholds)
    off = run_synthesis(world, VettingSwitches(**{flag: False}), thresholds)
    assert full.stats[stat] < full.stats["candidates"]  # the filter was rejecting something
    assert off.stats[stat] == off.stats["candidates"]  # and now lets everything through
    others = {"pass_manifold", "pass_sensitivity", "pass_mc"} - {stat}
    if flag != "vae":  # without the VAE there is no truncation, so later steps see more candidates
        assert off.stats["candidates"] == full.stats["candidates"]
        assert all(off.stats[k] == full.stats[k] for k in others)
        np.testing.assert_allclose(off.transitions.rewards, full.transitions.rewards, rtol=1e-6)
    assert off.stats["accepted"] > full.stats["accepted"]


def test_reward_penalty_flag_changes_rewards_only(world, median_thresholds):
    thresholds = median_thresholds
    full = run_synthesis(world, VettingSwitches(), thresholds)
    off = run_synthesis(world, VettingSwitches(reward_penalty=False), thresholds)
    assert all(off.stats[k] == full.stats[k] for k in ("candidates", "accepted", "pass_manifold", "pass_mc"))
    np.testing.assert_array_equal(off.valid, full.valid)
    np.testing.assert_allclose(off.transitions.observations, full.transitions.observations)
    penalised = full.transitions.rewards != off.transitions.rewards
    assert penalised.any() and full.stats["penalty_sum"] < off.stats["penalty_sum"] == off.stats["accepted"]
    # A penalised reward is below the model's own, whatever its sign; no reward is raised.
    assert (full.transitions.rewards[penalised] < off.transitions.rewards[penalised]).all()
    assert (full.transitions.rewards <= off.transitions.rewards).all()


def identity_model(wm):
    """The world model with its outputs zeroed: delta = 0 for every input, so s' = s (an identity map)."""
    inner = dict(wm.dynamics_params["params"])
    for name in ("coarse", "head_out"):
        inner[name] = jax.tree.map(jnp.zeros_like, inner[name])
    stats = wm.stats._replace(delta_mean=jnp.zeros_like(wm.stats.delta_mean))
    return wm._replace(dynamics_params={**wm.dynamics_params, "params": inner}, stats=stats)


def real_windows(world):
    """(states, actions, pad, hidden) of every 10th window of the world's trajectories, with zero GRU states."""
    _, _, spec, traj, _, _ = world
    states, actions, pad = windows_at(traj, jnp.arange(0, 2000, 10), spec.dynamics.history)
    return states, actions, pad, zero_hidden(spec.dynamics, (states.shape[0],))


def window_sensitivity(spec, model, windows, seed, switches):
    """`world_model.rollouts.sensitivity` of each window (PRNGKey(seed)), in one jitted call: one compile, not one
    per eager operation."""
    net = spec.dynamics_net

    @jax.jit
    def run(model, states, actions, pad, hidden):
        carries = net.apply(model.dynamics_params, states, actions, pad, method=net.prefix)
        return sensitivity(spec, model, states, actions, pad, hidden, carries, jax.random.PRNGKey(seed), switches)

    return np.asarray(run(model, *windows))


@pytest.mark.parametrize("scope", ["window", "last"])
def test_sensitivity_measures_the_model_not_the_perturbation(world, scope):
    """An identity model scores 0 on the default statistic (the predicted change) in either scope; the literal
    statistic (the variance of s' = s_pert + delta) scores the perturbation's own variance, sigma^2."""
    _, wm, spec, _, _, _ = world
    windows = real_windows(world)

    def stat(model, statistic):
        return window_sensitivity(spec, model, windows, 3, VettingSwitches(
            sensitivity_statistic=statistic, sensitivity_scope=scope, perturbation_sigma=0.1))

    ident = identity_model(wm)
    assert np.abs(stat(ident, "delta")).max() < 1e-10
    literal = stat(ident, "next_state")
    assert 0.5 * 0.01 < np.median(literal) < 1.5 * 0.01  # sample variance of 10 draws of sigma = 0.1
    trained = stat(wm, "delta")
    assert np.isfinite(trained).all() and np.median(trained) > 0


def test_sensitivity_scopes_differ_only_in_what_they_perturb(world):
    """"window" perturbs every real position, "last" only the current one: on windows whose history is padding
    both perturb the same inputs and agree in distribution; on real windows the history's perturbation counts."""
    _, wm, spec, _, _, _ = world
    states, actions, pad, hidden = real_windows(world)

    def stat(scope, pad):
        return window_sensitivity(spec, wm, (states, actions, pad, hidden), 4, VettingSwitches(sensitivity_scope=scope))

    real = stat("window", pad), stat("last", pad)
    assert not np.allclose(*real)  # the history's perturbation moves the prediction
    only_last_real = pad.at[:, :-1].set(1.0)
    # the two draw their noise differently, so compare distributions
    w, last = stat("window", only_last_real), stat("last", only_last_real)
    assert 0.5 < np.median(w) / np.median(last) < 2.0


@pytest.mark.parametrize("scope", ["window", "last"])
def test_perturbations_in_batches_give_the_statistic_of_all_at_once(world, scope):
    """`perturbation_batch` only splits the K perturbations into sequential groups (3 of 10 leaves a remainder):
    the same noise, the same statistic up to float rounding."""
    _, wm, spec, _, _, _ = world
    windows = real_windows(world)
    stat = lambda batch: window_sensitivity(spec, wm, windows, 4, VettingSwitches(
        sensitivity_scope=scope, perturbation_batch=batch))
    together = stat(0)
    for batch in (3, 5):
        np.testing.assert_allclose(stat(batch), together, rtol=1e-4, atol=1e-12)


def policy_space(world, states_wm):
    """World-model-normalised states as the policy (and so the transitions) sees them."""
    _, wm, _, _, policy, _ = world
    return (np.asarray(wm.denormalize(states_wm)) - np.asarray(policy.mean)) / np.asarray(policy.std)


def matching_first_rows(world, observations):
    """For each transition's observation, the episode-start row of the world's trajectories it equals, or -1."""
    traj = world[3]
    first = np.asarray(traj.first_rows)
    starts = policy_space(world, np.asarray(traj.states)[first])
    dist = np.abs(observations[:, None, :] - starts[None]).max(-1)
    return np.where(dist.min(1) < 1e-4, first[dist.argmin(1)], -1)


def test_reset_rollouts_start_at_episode_starts_persist_across_rounds_and_stop_at_the_time_limit(world):
    """An identity-like model with open thresholds never truncates or terminates, so trajectories last exactly the
    time limit: 7 steps over rounds of 3 end in the third round's first step and reset there."""
    b, limit = 32, 7
    rounds = reset_rounds(world, identity_model(world[1]), OPEN, [3, 3, 3], num_rollouts=b, time_limit=limit)
    ages = [r.age.tolist() for _, r in rounds]
    assert ages == [[3] * b, [6] * b, [2] * b]
    assert [int(s.stats["finished"]) for s, _ in rounds] == [0, 0, b]
    assert int(rounds[2][0].stats["finished_length"]) == limit * b and int(rounds[2][0].stats["finished_terminal"]) == 0
    for batch, _ in rounds:
        assert int(batch.stats["candidates"]) == int(batch.stats["accepted"]) == 3 * b  # no rollout idles
    obs = lambda i: rounds[i][0].transitions.observations.reshape(3, b, -1)
    next_obs = lambda i: rounds[i][0].transitions.next_observations.reshape(3, b, -1)
    # Round 2 goes on where round 1 stopped; round 3's second step is a fresh reset.
    np.testing.assert_array_equal(obs(1)[0], next_obs(0)[-1])
    assert (matching_first_rows(world, obs(0)[0]) >= 0).all() and (matching_first_rows(world, obs(2)[1]) >= 0).all()
    assert (rounds[2][0].transitions.dones == 0).all()  # the time limit is not a terminal state


def test_a_reset_window_is_padded_as_stage_one_pads_an_episode_start(world):
    """After one step from a reset the window is that of an episode's second row in stage 1: padding before the
    episode's first state (its state repeated, zero actions, flag 1), then the real positions."""
    from world_model.sequences import window_indices

    _, wm, spec, traj, _, _ = world
    (batch, r), = reset_rounds(world, identity_model(wm), OPEN, [1], num_rollouts=16)
    first = matching_first_rows(world, batch.transitions.observations)
    assert (first >= 0).all()
    _, stage1_pad = window_indices(jnp.asarray(first + 1), traj.episode_start, spec.dynamics.history)
    np.testing.assert_array_equal(r.pad, np.asarray(stage1_pad))
    padded = r.pad > 0
    assert padded.any() and (r.actions[padded] == 0).all()
    rollout_of_position = np.nonzero(padded)[0]
    np.testing.assert_allclose(r.states[padded], np.asarray(traj.states)[first[rollout_of_position]], atol=1e-6)


def test_reset_rollouts_reset_when_truncated_or_terminal(world):
    b = 16
    (cut, r), = reset_rounds(world, world[1], Thresholds(np.inf, -np.inf, np.inf, np.inf, np.inf), [4],
                             num_rollouts=b)
    s = {k: int(v) for k, v in cut.stats.items() if np.ndim(v) == 0}
    # Every step's candidate passes E_max, ends its trajectory with no transition, and a reset replaces it.
    assert s["candidates"] == s["truncated"] == s["finished"] == 4 * b and s["accepted"] == s["finished_length"] == 0
    assert r.ended.all() and (r.age == 0).all()
    falling = identity_model(world[1])
    falling = falling._replace(stats=falling.stats._replace(delta_mean=jnp.zeros_like(falling.stats.delta_mean)
                                                            .at[0].set(-50.0)))  # the height drops: unhealthy
    (fall, r), = reset_rounds(world, falling, OPEN, [4], num_rollouts=b)
    s = {k: int(v) for k, v in fall.stats.items() if np.ndim(v) == 0}
    assert (s["accepted"] == s["finished"] == s["finished_terminal"] == s["finished_terminal_accepted"]
            == s["finished_length"] == 4 * b)
    assert (fall.transitions.dones == 1).all() and r.ended.all()
    assert (matching_first_rows(world, fall.transitions.observations) >= 0).all()  # each step starts from a reset
    # A fall the manifold filter rejects still ends its trajectory, and is counted as not accepted.
    (off, _), = reset_rounds(world, falling, Thresholds(-np.inf, np.inf, np.inf, np.inf, np.inf), [4], num_rollouts=b)
    s = {k: int(v) for k, v in off.stats.items() if np.ndim(v) == 0}
    assert s["finished_terminal"] == 4 * b and s["accepted"] == s["finished_terminal_accepted"] == 0


def test_keep_falls_lets_predicted_falls_past_e_t_and_e_max_only(world):
    b = 16
    falling = identity_model(world[1])
    falling = falling._replace(stats=falling.stats._replace(delta_mean=jnp.zeros_like(falling.stats.delta_mean)
                                                            .at[0].set(-50.0)))  # every step is a fall
    closed = Thresholds(-np.inf, -np.inf, np.inf, np.inf, np.inf)  # E_t and E_max reject every candidate
    for keep_falls, accepted in ((False, 0), (True, 4 * b)):
        (fall, _), = reset_rounds(world, falling, closed, [4], num_rollouts=b, keep_falls=keep_falls)
        s = {k: int(v) for k, v in fall.stats.items() if np.ndim(v) == 0}
        assert s["accepted"] == s["finished_terminal_accepted"] == accepted
        assert s["truncated"] == (0 if keep_falls else 4 * b)
    # A candidate that does not fall is still truncated at E_max.
    (steady, _), = reset_rounds(world, identity_model(world[1]), closed, [4], num_rollouts=b, keep_falls=True)
    assert int(steady.stats["truncated"]) == 4 * b and int(steady.stats["accepted"]) == 0


def test_done_at_truncation_marks_the_last_kept_step_before_each_truncation(world, median_thresholds):
    """Only E_max rejects here, so a candidate not accepted is a truncation; a step continues its trajectory when
    its state is the last step's next state. The last kept step before a truncation, in the same round or (the
    round's last step) before the next round's first, gets done = 1, and nothing else changes."""
    b, h = 64, 3
    drifting = identity_model(world[1])  # a velocity grows by 1 a step: p rises along every trajectory
    drifting = drifting._replace(stats=drifting.stats._replace(delta_mean=drifting.stats.delta_mean.at[7].set(1.0)))
    thresholds = Thresholds(np.inf, median_thresholds.E_t, np.inf, np.inf, np.inf)
    plain = reset_rounds(world, drifting, thresholds, [h] * 4, num_rollouts=b)
    marked = reset_rounds(world, drifting, thresholds, [h] * 4, num_rollouts=b, done_at_truncation=True)
    steps = lambda x: np.concatenate([np.asarray(x).reshape(h, b, *np.shape(x)[1:]) for x in x])
    get = lambda rounds, field: steps([getattr(batch.transitions, field) for batch, _ in rounds])
    for field in ("observations", "actions", "rewards", "next_observations"):  # two programs: XLA's rounding
        np.testing.assert_allclose(get(plain, field), get(marked, field), rtol=1e-5, atol=1e-5)
    valid = steps([batch.valid for batch, _ in plain])
    np.testing.assert_array_equal(valid, steps([batch.valid for batch, _ in marked]))
    obs, next_obs = get(plain, "observations"), get(plain, "next_observations")
    continues = np.all(obs[1:] == next_obs[:-1], -1)  # [steps - 1, b]
    cut_next = continues & ~valid[1:]
    flipped = (get(marked, "dones") != get(plain, "dones"))[:-1]
    assert cut_next.sum() > 10 and (flipped == (cut_next & (get(plain, "dones")[:-1] == 0))).all()
    assert (get(marked, "dones") >= get(plain, "dones")).all()


def test_reset_rollouts_carry_window_and_gru_state_across_rounds(world):
    """Two rounds of 3 steps give the transitions one round of 6 gives, for every rollout that does not end: the
    window and the GRU state are carried over whole (no noise, no checks, so nothing else draws keys)."""
    b = 64
    (_, start), = reset_rounds(world, world[1], OPEN, [1], switches=NO_CHECKS, num_rollouts=b, noise=0.0)
    assert np.abs(start.hidden).max() > 0
    (one, _), = reset_rounds(world, world[1], OPEN, [6], switches=NO_CHECKS, num_rollouts=b, noise=0.0,
                             rollouts=start, key=1)
    two = reset_rounds(world, world[1], OPEN, [3, 3], switches=NO_CHECKS, num_rollouts=b, noise=0.0, rollouts=start,
                       key=2)
    field = lambda batch, name, h: getattr(batch.transitions, name).reshape(h, b, -1)
    whole = ~start.ended & (field(one, "dones", 6)[..., 0] == 0).all(0)
    assert whole.sum() >= b // 4
    for name in ("observations", "actions", "rewards", "next_observations"):
        joined = np.concatenate([field(two[0][0], name, 3), field(two[1][0], name, 3)])
        np.testing.assert_allclose(joined[:, whole], field(one, name, 6)[:, whole], rtol=1e-5, atol=1e-5)


def test_age_buckets_label_every_age_below_the_limit():
    from world_model.rollouts import age_buckets

    assert age_labels(5) == ["0", "1", "2", "3", "4"]
    assert age_labels(1000)[-3:] == ["100-199", "200-499", "500-999"]
    onehot = np.asarray(age_buckets(jnp.array([0, 4, 5, 9, 10, 999]), 1000))
    assert onehot.argmax(1).tolist() == [0, 4, 5, 5, 6, 11] and (onehot.sum(1) == 1).all()


TINY_RUN = ["--num_epochs", "4", "--updates_per_epoch", "8", "--eval_every", "2", "--eval_episodes", "1",
            "--num_seeds", "2", "--wandb_mode", "disabled", "--rebrac.hidden_dim", "16", "--rebrac.batch_size", "32",
            "--rebrac.num_layers", "1",  # one hidden layer: a smaller program to compile; the run needs no depth
            "--morebrac.warmup_updates", "8", "--morebrac.synth_every", "4", "--morebrac.rollouts", "16",
            "--morebrac.synthetic_capacity", "256", "--morebrac.salient_capacity", "64",
            "--morebrac.calibration_windows", "256"]


def wm_args(world):
    cfg = world[0]
    out = []
    for k, v in WM.items():
        out += [f"--world_model.{k}", str(v)]
    return out + ["--world_model.dataset_paths", f"[{cfg.dataset_paths[0]}]", "--world_model.cache_dir", cfg.cache_dir]


def test_morebrac_end_to_end(world, hopper_random_file, tmp_path):
    summary = morebrac.main(["--dataset_path", hopper_random_file, "--output_dir", str(tmp_path), "--run_name",
                             "mb", *TINY_RUN, *wm_args(world)])
    folder = tmp_path / "mb"
    records = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
    epochs = [r for r in records if "critic_loss" in r]
    assert "synth/acceptance_rate" not in epochs[0]  # epoch 1 is the warm-up: offline only
    for r in epochs[1:]:
        assert len(r["synth/acceptance_rate"]) == 2
        # Two synthesis rounds per epoch advance the 16 live rollouts (reset starts) 5 steps each: none idles.
        assert r["synth/candidates"] == [2 * 16 * 5] * 2
        assert sum(r[f"synth/age{label}_candidates"][0] for label in age_labels(1000)) == 2 * 16 * 5
    # Rollouts persist across rounds and epochs: by the last epoch some have lived past one round's 5 steps.
    assert epochs[-1]["synth/live_mean_age"][0] > 0
    assert sum(epochs[-1][f"synth/age{label}_candidates"][0] for label in age_labels(1000)[5:]) > 0
    assert {"synth/mean_trajectory_length", "synth/mean_model_score", "synth/finished_trajectories"} <= set(epochs[-1])
    assert epochs[-1]["synth/synthetic_fill"][0] > 0
    extra = json.loads((folder / "extra.json").read_text())
    assert set(extra["thresholds"]) == {"E_t", "E_max", "S_t", "D_t", "l_p"} and extra["world_model"]["r2_state"]
    assert len(summary["normalized_score"]["per_seed"]) == 2


def test_ablation_configs_reach_the_algorithm(world, hopper_random_file):
    config = morebrac.load_config(morebrac.MoReBRACConfig, ("rebrac", "morebrac", "world_model"),
                                  ["--dataset_path", hopper_random_file, *TINY_RUN, "--morebrac.hybrid_sampling",
                                   "false", "--morebrac.use_vae", "false"])
    thresholds = Thresholds(1.0, 2.0, 1.0, 1.0, 1.0)
    algo = morebrac.make_morebrac(config, env_spec("hopper"), thresholds, StateNormalizer.identity(11))
    assert algo.warmup_epochs == 0  # no hybrid sampling: uniform from the start
    config.morebrac.hybrid_sampling = True
    assert morebrac.make_morebrac(config, env_spec("hopper"), thresholds,
                                  StateNormalizer.identity(11)).warmup_epochs == 1
    with pytest.raises(ValueError, match="multiple of morebrac.synth_every"):
        config.morebrac.synth_every = 3
        morebrac.make_morebrac(config, env_spec("hopper"), thresholds, StateNormalizer.identity(11))


def test_a_synthesis_draw_changes_the_rounds_key_only():
    key = jax.random.PRNGKey(3)
    own = morebrac.round_keys(key)
    assert all(np.array_equal(a, b) for a, b in zip(own, jax.random.split(key, 3)))
    assert all(np.array_equal(a, b) for a, b in zip(own, morebrac.round_keys(key, 0)))
    for draw in (1, 2):
        agent_key, synth_key, batch_key = morebrac.round_keys(key, draw)
        assert np.array_equal(agent_key, own[0]) and np.array_equal(batch_key, own[2])
        assert not np.array_equal(synth_key, own[1])
    assert not np.array_equal(morebrac.round_keys(key, 1)[1], morebrac.round_keys(key, 2)[1])
    with pytest.raises(ValueError, match="synthesis_draw"):
        MoReBRACParams(synthesis_draw=-1).validate()


def test_a_threshold_that_passes_no_real_window_is_warned_about():
    stats = {"p": np.linspace(1, 5, 50), "sensitivity": np.linspace(0, 1, 50), "mc_std": np.linspace(0, 1, 50)}
    p = MoReBRACParams(E_t="-1", E_max="0.5")
    warnings = morebrac.threshold_warnings(Thresholds(-1.0, 0.5, 0.9, 0.9, 3.0), stats, p)
    assert len(warnings) == 2 and "morebrac.E_t = -1" in warnings[0] and "every rollout" in warnings[1]
    assert morebrac.threshold_warnings(Thresholds(4.0, 5.0, 0.9, 0.9, 3.0), stats, MoReBRACParams()) == []
    assert morebrac.threshold_warnings(Thresholds(-1.0, 0.5, 0.9, 0.9, 3.0), stats, MoReBRACParams(use_vae=False)) == []

