"""IQL's losses, weights, update wiring, reward scale and actor schedule against values computed by hand in numpy,
and a tiny end-to-end run."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from algorithms import iql
from algorithms.iql import IQL, IQLParams, advantage_weights, expectile_loss, reward_scale
from offrl.datasets import load_dataset
from offrl.policies import load_policy
from tests.reference import hopper_arrays, np_critics, np_mlp, random_transitions, write_d4rl

OBS, ACT = 3, 2
P = IQLParams(hidden_dim=8, batch_size=16, gamma=0.9, iql_tau=0.8, beta=2.0, max_weight=5.0)


def np_value(params, obs):
    return np_mlp(params["params"]["MLP_0"], obs)[:, 0]


def np_actor_mean(params, obs):
    return np.tanh(np_mlp(params["params"]["MLP_0"], obs))


def fixed_batch(n=16, seed=0):
    return random_transitions(n, OBS, ACT, seed)


def make(deterministic=False, total_updates=10):
    model = IQL.create(IQLParams(**{**P.__dict__, "iql_deterministic": deterministic}), ACT, total_updates)
    state = model.init(jax.random.PRNGKey(0), OBS, ACT)
    # A Q target unlike Q, so that a mix-up would show.
    critic = state.critic._replace(target_params=jax.tree.map(lambda x: x + 0.05, state.critic.params))
    if not deterministic:
        actor_params = jax.tree.map(lambda x: x, state.actor.params)
        actor_params["params"]["log_std"] = jnp.array([-0.4, 0.6])
        state = state._replace(actor=state.actor._replace(params=actor_params))
    return model, state._replace(critic=critic)


@pytest.fixture(scope="module")
def gaussian():
    """The Gaussian IQL of P with 10 updates in all, its state, and its update compiled once for all tests."""
    model, state = make()
    return model, state, jax.jit(model.update)


def test_expectile_loss_by_hand():
    u = np.array([-2.0, -0.5, 0.0, 0.3, 1.5], np.float32)
    weights = np.where(u < 0, 1 - 0.7, 0.7)
    np.testing.assert_allclose(expectile_loss(jnp.asarray(u), 0.7), np.mean(weights * u**2), rtol=1e-6)
    np.testing.assert_allclose(expectile_loss(jnp.asarray(u), 0.5), 0.5 * np.mean(u**2), rtol=1e-6)


def test_advantage_weights_are_clipped_and_constant():
    adv = jnp.array([-3.0, 0.0, 0.5, 2.0, 40.0])
    expected = np.minimum(np.exp(3.0 * np.asarray(adv, np.float64)), 100.0)
    np.testing.assert_allclose(advantage_weights(adv, 3.0, 100.0), expected, rtol=1e-6)
    assert float(advantage_weights(adv, 3.0, 100.0)[-1]) == 100.0
    grad = jax.grad(lambda a: advantage_weights(a, 3.0, 100.0).sum())(adv)
    np.testing.assert_array_equal(grad, 0.0)


def test_value_and_critic_losses_by_hand(gaussian):
    model, state, _ = gaussian
    b = fixed_batch()
    target_q = np_critics(state.critic.target_params, b.observations, b.actions, False).min(0)
    v = np_value(state.value.params, b.observations)
    loss, (advantage, info) = model.value_loss(state.value.params, b, jnp.asarray(target_q, jnp.float32))
    u = target_q - v
    np.testing.assert_allclose(advantage, u, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(loss, np.mean(np.where(u < 0, 0.2, 0.8) * u**2), rtol=1e-4)
    np.testing.assert_allclose(info["v_mean"], v.mean(), rtol=1e-4, atol=1e-6)

    next_v = np_value(state.value.params, b.next_observations)
    target = b.rewards + 0.9 * (1 - b.dones) * next_v
    q = np_critics(state.critic.params, b.observations, b.actions, False)
    loss, info = model.critic_loss(state.critic.params, b, jnp.asarray(next_v, jnp.float32))
    np.testing.assert_allclose(loss, (((q - target) ** 2).mean(1)).mean(), rtol=1e-4)
    np.testing.assert_allclose(info["q_mean"], q.mean(), rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("deterministic", [False, True])
def test_actor_loss_by_hand(deterministic):
    model, state = make(deterministic)
    b = fixed_batch()
    weights = np.random.default_rng(1).uniform(0, 5, 16)
    loss, _ = model.actor_loss(state.actor.params, b, jnp.asarray(weights, jnp.float32))
    mean = np_actor_mean(state.actor.params, b.observations)
    if deterministic:
        bc = ((mean - b.actions) ** 2).sum(-1)
    else:
        log_std = np.array([-0.4, 0.6])
        log_prob = -0.5 * ((b.actions - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
        bc = -log_prob.sum(-1)
    np.testing.assert_allclose(loss, np.mean(weights * bc), rtol=1e-4)


def test_gaussian_actor_log_std_is_clipped_and_evaluation_uses_the_mean(gaussian):
    model, state, _ = gaussian
    params = jax.tree.map(lambda x: x, state.actor.params)
    params["params"]["log_std"] = jnp.array([-25.0, 3.0])
    obs = fixed_batch().observations
    mean, log_std = model.actor.apply(params, obs)
    np.testing.assert_array_equal(log_std, [-20.0, 2.0])
    algo = iql.make_algorithm(iql.IQLConfig(iql=P), OBS, ACT)
    act = algo.act(algo.policy_params(state._replace(actor=state.actor._replace(params=params))), obs)
    np.testing.assert_allclose(act, np_actor_mean(params, obs), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(act, mean)


def test_one_update_reads_the_starting_networks_then_moves_the_q_target(gaussian):
    """V on min Q'(s, a); Q on r + gamma (1 - d) V_old(s'); actor weights from Q' - V_old; then Polyak."""
    model, state, update = gaussian
    b = fixed_batch(seed=2)
    new, info = update(state, b)
    target_q = jnp.asarray(np_critics(state.critic.target_params, b.observations, b.actions, False).min(0), jnp.float32)
    old_v = np_value(state.value.params, b.observations)
    next_v = jnp.asarray(np_value(state.value.params, b.next_observations), jnp.float32)
    weights = jnp.asarray(np.minimum(np.exp(2.0 * (np.asarray(target_q) - old_v)), 5.0), jnp.float32)

    @jax.jit
    def expected(state, target_q, next_v, weights):
        def step(learner, loss, *args, opt):
            grads = jax.grad(lambda p: loss(p, *args)[0])(learner.params)
            return learner.apply_gradients(grads, opt).params

        return (step(state.value, model.value_loss, b, target_q, opt=model.value_opt),
                step(state.critic, model.critic_loss, b, next_v, opt=model.critic_opt),
                step(state.actor, model.actor_loss, b, weights, opt=model.actor_opt))

    close = lambda a, e: jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=2e-4, atol=1e-6), a, e)
    value, critic, actor = expected(state, target_q, next_v, weights)
    close(new.value.params, value)
    close(new.critic.params, critic)
    close(new.actor.params, actor)
    close(new.critic.target_params, jax.tree.map(lambda p, t: P.tau * p + (1 - P.tau) * t, new.critic.params,
                                                 state.critic.target_params))
    np.testing.assert_allclose(info["weight_mean"], np.asarray(weights).mean(), rtol=1e-4)


def test_cosine_actor_learning_rate_counts_updates_across_epochs():
    """On the deterministic variant, whose epoch no other test runs."""
    p = IQLParams(**{**P.__dict__, "iql_deterministic": True})
    config = iql.IQLConfig(num_epochs=2, updates_per_epoch=3, iql=p)
    model = IQL.create(p, ACT, total_updates=6)
    np.testing.assert_allclose(model.actor_schedule(2), 3e-4 * 0.5 * (1 + np.cos(np.pi * 2 / 6)), rtol=1e-6)
    np.testing.assert_allclose(model.actor_schedule(6), 0.0, atol=1e-12)
    algo = iql.make_algorithm(config, OBS, ACT)
    state = algo.init(jax.random.PRNGKey(3))
    data = jax.device_put(fixed_batch(64, seed=3))
    epoch = jax.jit(algo.epoch)
    state, _ = epoch(state, data)
    state, info = epoch(state, data)
    assert "log_std" not in state.actor.params["params"]
    assert all(np.isfinite(v) for v in jax.device_get(info).values())
    expected = np.mean([3e-4 * 0.5 * (1 + np.cos(np.pi * k / 6)) for k in (3, 4, 5)])
    np.testing.assert_allclose(info["actor_lr"], expected, rtol=1e-5)
    assert int(state.actor.opt_state[1].count) == 6 and int(state.critic.opt_state[0].count) == 6


def test_the_update_uses_the_scheduled_rate(gaussian):
    """After k earlier updates (zero moments), Adam moves log_std by lr_k * m_hat / (sqrt(v_hat) + eps)."""
    model, state, update = gaussian
    k = 4
    adam, sched = state.actor.opt_state
    state = state._replace(actor=state.actor._replace(
        opt_state=(adam._replace(count=jnp.asarray(k, jnp.int32)), sched._replace(count=jnp.asarray(k, jnp.int32)))))
    b = fixed_batch(seed=4)
    new, _ = update(state, b)
    target_q = np_critics(state.critic.target_params, b.observations, b.actions, False).min(0)
    weights = np.minimum(np.exp(2.0 * (target_q - np_value(state.value.params, b.observations))), 5.0)
    g = jax.grad(lambda p: model.actor_loss(p, b, jnp.asarray(weights, jnp.float32))[0])(state.actor.params)
    g = np.asarray(g["params"]["log_std"], np.float64)
    lr = 3e-4 * 0.5 * (1 + np.cos(np.pi * k / 10))
    m_hat, v_hat = 0.1 * g / (1 - 0.9 ** (k + 1)), 0.001 * g**2 / (1 - 0.999 ** (k + 1))
    moved = np.asarray(new.actor.params["params"]["log_std"]) - np.array([-0.4, 0.6])
    np.testing.assert_allclose(moved, -lr * m_hat / (np.sqrt(v_hat) + 1e-8), rtol=1e-3)


def test_reward_scale_from_hand_built_episodes(tmp_path):
    arrays = hopper_arrays(10)
    arrays["rewards"] = np.array([1, 2, 3, 1, 1, 1, 1, 10, 10, 4], np.float32)
    arrays["terminals"][2] = True  # episode 0: steps 0-2, return 6
    arrays["timeouts"][6] = True  # episode 1: steps 3-6, return 4 (the time-out step's reward counts)
    # episode 2: steps 7-9, cut by the end of the file, return 24
    dataset = load_dataset(dataset_path=write_d4rl(tmp_path / "episodes.hdf5", **arrays), env="hopper")
    np.testing.assert_allclose(dataset.episode_returns, [6, 4, 24])
    assert reward_scale(dataset.episode_returns) == pytest.approx(1000 / (24 - 4))
    with pytest.raises(ValueError, match="normalize_reward false"):
        reward_scale(np.array([5.0, 5.0]))


def test_smoke_run_writes_finite_scores(tmp_path, hopper_random_file):
    summary = iql.main(["--dataset_path", hopper_random_file, "--output_dir", str(tmp_path), "--run_name", "iql",
                        "--num_epochs", "2", "--updates_per_epoch", "5", "--eval_every", "2", "--eval_episodes",
                        "1", "--num_seeds", "2", "--wandb_mode", "disabled", "--iql.hidden_dim", "16",
                        "--iql.num_layers", "1",  # one hidden layer: a smaller program to compile
                        "--iql.batch_size", "32", "--iql.normalize_reward", "true"])  # on: the scale is written
    folder = tmp_path / "iql"
    scores = json.loads((folder / "final_scores.json").read_text())
    assert scores["seeds"] == [0, 1] and scores["updates"] == 10
    per_seed = scores["normalized_score"]["per_seed"]
    assert np.isfinite(per_seed).all() and len(per_seed) == 2
    assert summary["normalized_score"] == scores["normalized_score"]
    scale = json.loads((folder / "extra.json").read_text())["reward_scale"]
    assert scale == pytest.approx(reward_scale(load_dataset(dataset_path=hopper_random_file).episode_returns))
    actor = load_policy(str(folder / "actor_seed1.npz"), 11, 3)
    assert actor.mean.shape == (11,)
