"""SAC-RND's losses, critic target, temperature and RND bonus against numpy forward passes; the update order; RND
frozen after pretraining; a tiny end-to-end run."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from algorithms import sac_rnd
from algorithms.sac_rnd import (
    SACRND,
    InputMoments,
    RNDState,
    RunningMoments,
    SACRNDConfig,
    SACRNDParams,
    make_algorithm,
)
from offrl.networks import Learner, export_actor
from offrl.policies import load_policy
from offrl.run_dir import load_config
from tests.reference import np_critics, random_transitions

OBS, ACT, B = 3, 2, 16
P = SACRNDParams(hidden_dim=8, num_layers=2, rnd_hidden_dim=8, rnd_embedding_dim=4, rnd_num_layers=2, batch_size=B,
                 gamma=0.9, actor_beta=0.3, critic_beta=0.7, init_alpha=0.5)
MOMENTS = InputMoments(jnp.array([0.1, -0.2, 0.3]), jnp.array([1.5, 0.5, 2.0]), jnp.array([0.05, -0.1]),
                       jnp.array([0.6, 0.4]))
ERROR_STD = 1.5


# numpy forward passes, from the parameter dicts
def f64(x):
    return np.asarray(x, np.float64)


def dense(layer, x):
    return x @ f64(layer["kernel"]) + f64(layer["bias"])


def relu(x):
    return np.maximum(x, 0.0)


def np_actor(params, obs):
    mlp = params["params"]["MLP_0"]
    x = obs
    for i in range(len(mlp) - 1):
        x = relu(dense(mlp[f"Dense_{i}"], x))
    return dense(mlp[f"Dense_{len(mlp) - 1}"], x), np.clip(dense(params["params"]["log_std"], x), -5.0, 2.0)


def np_sample(params, obs, eps):
    """tanh(mean + std eps) and its log-density, with the tanh correction written plainly (float64)."""
    mean, log_std = np_actor(params, obs)
    actions = np.tanh(mean + np.exp(log_std) * eps)
    log_prob = -0.5 * eps**2 - log_std - 0.5 * np.log(2 * np.pi) - np.log(1.0 - actions**2)
    return actions, log_prob.sum(-1)


def np_predictor(params, feature, context):
    p = params["params"]
    bilinear = p["BilinearDense_0"]
    x = relu(np.einsum("bi,kij,bj->bk", feature, f64(bilinear["kernel"]), context) + f64(bilinear["bias"]))
    n = len([k for k in p if k.startswith("Dense")])
    for i in range(n - 1):
        x = relu(dense(p[f"Dense_{i}"], x))
    return dense(p[f"Dense_{n - 1}"], x)


def np_prior(params, feature, context):
    p = params["params"]
    scale, shift = np.split(dense(p["Dense_0"], context), 2, axis=-1)  # the FiLM layer
    n = len([k for k in p if k.startswith("Dense")])
    x = feature
    for i in range(1, n - 1):
        x = dense(p[f"Dense_{i}"], x)
        if i == n - 2:
            x = scale * x + shift
        x = relu(x)
    return dense(p[f"Dense_{n - 1}"], x)


def np_bonus(rnd: RNDState, obs, actions, moments=MOMENTS):
    s = (obs - f64(moments.state_mean)) / (f64(moments.state_std) + 1e-8)
    a = (actions - f64(moments.action_mean)) / (f64(moments.action_std) + 1e-8)
    error = ((np_predictor(rnd.predictor.params, a, s) - np_prior(rnd.prior_params, a, s)) ** 2).sum(-1)
    return error / np.sqrt(float(rnd.error_moments.var))


def fixed_batch(n=B, seed=0):
    return random_transitions(n, OBS, ACT, seed)


def perturbed(tree, seed, scale):
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: jnp.asarray(x + scale * rng.standard_normal(x.shape), jnp.float32), tree)


@pytest.fixture(scope="module")
def fresh():
    """SAC-RND and one seed's initial state (jitted: XLA compiles faster than op-by-op here)."""
    sr = SACRND.create(P, ACT, MOMENTS)
    return sr, jax.jit(lambda key: sr.init(key, OBS, ACT))(jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def setup(fresh):
    sr, state = fresh
    # A target unlike the critic, an actor with visible means and stds, and an error std that is not 1.
    actor = state.actor._replace(params=perturbed(state.actor.params, 1, 0.3))
    critic = state.critic._replace(target_params=jax.tree.map(lambda x: x + 0.05, state.critic.params))
    rnd = state.rnd._replace(error_moments=RunningMoments(jnp.float32(0.3), jnp.float32(ERROR_STD**2),
                                                          jnp.float32(100.0)))
    return sr, state._replace(actor=actor, critic=critic, rnd=rnd), fixed_batch()


def tree_equal(a, b):
    return all(jax.tree.leaves(jax.tree.map(lambda x, y: np.array_equal(np.asarray(x), np.asarray(y)), a, b)))


def test_init_follows_the_official_code(fresh):
    _, state = fresh
    mlp = state.actor.params["params"]["MLP_0"]
    np.testing.assert_array_equal(mlp["Dense_0"]["bias"], np.float32(0.1))
    assert np.abs(mlp["Dense_0"]["kernel"]).max() <= 1 / np.sqrt(OBS)
    for head in (mlp["Dense_2"], state.actor.params["params"]["log_std"]):
        assert np.abs(head["kernel"]).max() <= 1e-3 and np.abs(head["bias"]).max() <= 1e-3
    assert tree_equal(state.critic.params, state.critic.target_params)
    np.testing.assert_allclose(np.exp(state.log_alpha.params), 0.5, rtol=1e-6)
    predictor, prior = state.rnd.predictor.params["params"], state.rnd.prior_params["params"]
    bilinear = predictor["BilinearDense_0"]  # x = the action, z = the state
    assert bilinear["kernel"].shape == (8, ACT, OBS) and np.abs(bilinear["bias"]).max() <= 1 / np.sqrt(ACT)
    assert prior["Dense_0"]["kernel"].shape == (OBS, 16)  # FiLM (gamma, beta) from the state
    assert prior["Dense_1"]["kernel"].shape == (ACT, 8)  # the action's stream
    assert np.abs(prior["Dense_3"]["bias"]).max() <= 1 / np.sqrt(8) and np.ptp(prior["Dense_3"]["bias"]) > 0
    assert float(state.rnd.error_moments.count) == pytest.approx(1e-4)


def update_by_hand(sr, state, b):
    """The official order: actor on the old critic, alpha on that step's entropy, critic with a' from the new actor
    and the old alpha, then the Polyak target."""
    key, actor_key, critic_key, _ = jax.random.split(state.key, 4)
    grads, info = jax.grad(sr.actor_loss, has_aux=True)(state.actor.params, state, b, actor_key)
    actor = state.actor.apply_gradients(grads, sr.actor_opt)
    log_alpha = state.log_alpha.apply_gradients(jax.grad(sr.alpha_loss)(state.log_alpha.params, info["entropy"]),
                                                sr.alpha_opt)
    target = sr.critic_target(state._replace(actor=actor), b, critic_key)
    critic_grads, _ = jax.grad(sr.critic_loss, has_aux=True)(state.critic.params, b, target)
    critic = state.critic.apply_gradients(critic_grads, sr.critic_opt).update_target(P.tau)
    return actor, log_alpha, critic, key


@pytest.fixture(scope="module")
def computed(setup):
    """Losses, target and updates on the fixed batch, in one jitted program (one XLA compile for all)."""
    sr, state, b = setup

    @jax.jit
    def run(state):
        target = sr.critic_target(state, b, jax.random.PRNGKey(8))
        return {"actor": sr.actor_loss(state.actor.params, state, b, jax.random.PRNGKey(7)), "target": target,
                "critic": sr.critic_loss(state.critic.params, b, target), "update": sr.update(state, b),
                "by_hand": update_by_hand(sr, state, b)}

    return run(state)


def test_actor_loss_by_hand(setup, computed):
    _, state, b = setup
    loss, info = computed["actor"]
    eps = f64(jax.random.normal(jax.random.PRNGKey(7), (B, ACT)))
    actions, log_prob = np_sample(state.actor.params, b.observations, eps)
    bonus = np_bonus(state.rnd, b.observations, actions)
    q = np_critics(state.critic.params, b.observations, actions, True).min(0)
    expected = np.mean(0.5 * log_prob + 0.3 * bonus - q)
    np.testing.assert_allclose(loss, expected, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(info["entropy"], -log_prob.mean(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(info["rnd_policy"], bonus.mean(), rtol=1e-4)
    assert bonus.std() > 0.05 * bonus.mean()  # the bonus is not a constant here


def test_critic_target_and_loss_by_hand(setup, computed):
    _, state, b = setup
    eps = f64(jax.random.normal(jax.random.PRNGKey(8), (B, ACT)))
    next_a, next_log_prob = np_sample(state.actor.params, b.next_observations, eps)
    next_q = np_critics(state.critic.target_params, b.next_observations, next_a, True).min(0)
    bonus = np_bonus(state.rnd, b.next_observations, next_a)
    expected = b.rewards + 0.9 * (1 - b.dones) * (next_q - 0.5 * next_log_prob - 0.7 * bonus)
    np.testing.assert_allclose(computed["target"], expected, rtol=1e-4, atol=1e-5)

    loss, info = computed["critic"]  # on the JAX target, equal to `expected` to 1e-4
    q = np_critics(state.critic.params, b.observations, b.actions, True)
    np.testing.assert_allclose(loss, ((q - expected) ** 2).mean(1).sum(), rtol=1e-4)
    np.testing.assert_allclose(info["q_min"], q.min(0).mean(), rtol=1e-4, atol=1e-6)


def test_temperature_loss_and_its_step(setup, computed):
    sr, state, _ = setup
    log_alpha = jnp.float32(np.log(0.5))
    for entropy in (-3.0, 1.0):
        np.testing.assert_allclose(sr.alpha_loss(log_alpha, entropy), 0.5 * (entropy + ACT), rtol=1e-6)
        np.testing.assert_allclose(jax.grad(sr.alpha_loss)(log_alpha, entropy), 0.5 * (entropy + ACT), rtol=1e-6)
    # In an update, alpha takes one Adam step (lr * sign of the gradient) on that step's batch entropy.
    new_state, info = computed["update"]
    step = float(new_state.log_alpha.params - state.log_alpha.params)
    assert step == pytest.approx(-1e-3 * np.sign(float(info["entropy"]) + ACT), rel=1e-3)
    np.testing.assert_allclose(info["alpha"], 0.5, rtol=1e-6)


def test_update_order_matches_the_official_one(setup, computed):
    _, state, _ = setup
    got, _ = computed["update"]
    for a, e in zip((got.actor, got.log_alpha, got.critic, got.key), computed["by_hand"]):
        jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-7), a, e)
    assert tree_equal(got.rnd, state.rnd)
    assert not tree_equal(got.actor.params, state.actor.params)
    # Polyak: target' = tau * online' + (1 - tau) * target
    expected = jax.tree.map(lambda p, t: P.tau * p + (1 - P.tau) * t, got.critic.params, state.critic.target_params)
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-6), got.critic.target_params, expected)


def test_bonus_is_zero_when_the_predictor_equals_the_prior(setup):
    sr, state, b = setup
    twin = sr._replace(predictor=sr.prior)  # the predictor network made the prior itself
    rnd = RNDState(Learner(state.rnd.prior_params, None, ()), state.rnd.prior_params, state.rnd.error_moments)

    @jax.jit
    def bonus_and_grads(rnd):
        grads = jax.grad(lambda p: twin.rnd_loss(p, rnd.prior_params, b)[0])(rnd.predictor.params)
        return twin.rnd_bonus(rnd, b.observations, b.actions), grads

    bonus, grads = bonus_and_grads(rnd)
    np.testing.assert_array_equal(bonus, 0.0)
    assert all(np.all(g == 0) for g in jax.tree.leaves(grads))
    assert np.all(np.asarray(sr.rnd_bonus(state.rnd, b.observations, b.actions)) > 0)


def test_bonus_normalisation(setup):
    sr, state, b = setup
    bonus = np.asarray(sr.rnd_bonus(state.rnd, b.observations, b.actions))
    np.testing.assert_allclose(bonus, np_bonus(state.rnd, b.observations, b.actions), rtol=1e-4)
    # Divided by the std of the error: four times the variance halves it.
    wider = state.rnd._replace(error_moments=state.rnd.error_moments._replace(var=4 * state.rnd.error_moments.var))
    np.testing.assert_allclose(sr.rnd_bonus(wider, b.observations, b.actions), bonus / 2, rtol=1e-5)
    # Inputs are standardised by the dataset's moments: the same as identity moments on standardised inputs.
    identity = sr._replace(moments=InputMoments(jnp.zeros(OBS), jnp.ones(OBS), jnp.zeros(ACT), jnp.ones(ACT)))
    s = (b.observations - MOMENTS.state_mean) / MOMENTS.state_std
    a = (b.actions - MOMENTS.action_mean) / MOMENTS.action_std
    np.testing.assert_allclose(identity.rnd_bonus(state.rnd, s, a), bonus, rtol=1e-4)
    # The running moments over batches are the moments of all errors seen.
    rng = np.random.default_rng(3)
    chunks = [rng.gamma(2.0, 1.5, 64) for _ in range(5)]
    moments = RunningMoments.create()
    for chunk in chunks:
        moments = moments.update(jnp.asarray(chunk, jnp.float32))
    everything = np.concatenate(chunks)
    np.testing.assert_allclose([moments.mean, moments.std], [everything.mean(), everything.std()], rtol=1e-4)
    fitted = InputMoments.fit(b.observations, b.actions)
    np.testing.assert_allclose(fitted.state_std, b.observations.std(0), rtol=1e-5)


def test_rnd_is_pretrained_then_frozen(fresh):
    config = SACRNDConfig(num_epochs=3, updates_per_epoch=4, sac_rnd=P)
    algo = make_algorithm(config, OBS, ACT, MOMENTS)
    assert algo.warmup_epochs == 1
    data = jax.device_put(fixed_batch(64, seed=4))
    state = fresh[1]  # what algo.init(PRNGKey(0)) makes
    pretrained, info = jax.jit(algo.warmup_epoch)(state, data)
    assert set(info) == {"rnd_loss", "rnd_std", "rnd_data", "rnd_random"}
    assert not tree_equal(pretrained.rnd.predictor.params, state.rnd.predictor.params)
    assert tree_equal(pretrained.rnd.prior_params, state.rnd.prior_params)
    assert float(pretrained.rnd.error_moments.count) == pytest.approx(4 * B + 1e-4)
    assert float(pretrained.rnd.error_moments.std) > 0
    # pretraining leaves SAC alone
    for name in ("actor", "critic", "log_alpha"):
        assert tree_equal(getattr(pretrained, name), getattr(state, name))
    sac_epoch = jax.jit(algo.epoch)
    trained, info = sac_epoch(*sac_epoch(pretrained, data)[:1], data)
    assert {"actor_loss", "critic_loss", "alpha", "alpha_loss", "entropy", "rnd_policy", "q_min"} <= set(info)
    assert tree_equal(trained.rnd, pretrained.rnd)  # predictor, its Adam state, prior and error moments
    assert not tree_equal(trained.actor.params, pretrained.actor.params)
    assert not tree_equal(trained.critic.target_params, pretrained.critic.target_params)
    assert int(trained.actor.opt_state[0].count) == 8 and int(trained.rnd.predictor.opt_state[0].count) == 4


def test_exported_actor_is_the_deterministic_policy(setup, tmp_path):
    sr, state, b = setup
    export_actor(state.actor.params, np.zeros(OBS), np.ones(OBS), tmp_path / "actor.npz")
    policy = load_policy(str(tmp_path / "actor.npz"), OBS, ACT)
    expected = np.asarray(sr.act(state.actor.params, b.observations))
    got = np.stack([policy(o, np.random.default_rng(0)) for o in b.observations])
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
    assert np.abs(expected).max() > 0.05


def test_config_defaults_and_checks():
    config = load_config(SACRNDConfig, "sac_rnd", ["--config", "configs/hopper_medium.yaml"])
    # hopper-medium's file sets only the betas (25, CORL's); everything else is SACRNDParams' default
    assert config.dataset == "hopper-medium-v2" and config.sac_rnd == SACRNDParams(actor_beta=25.0, critic_beta=25.0)
    assert config.num_epochs == 3001 and config.updates_per_epoch == 1000 and not config.normalize_states
    with pytest.raises(ValueError, match="rnd_pretrain_epochs must be at least 1"):
        make_algorithm(SACRNDConfig(sac_rnd=SACRNDParams(rnd_pretrain_epochs=0)), OBS, ACT, MOMENTS)
    with pytest.raises(ValueError, match="counts the RND pretraining epochs"):
        make_algorithm(SACRNDConfig(num_epochs=1), OBS, ACT, MOMENTS)


def test_smoke_run_writes_final_scores(tmp_path, hopper_random_file):
    summary = sac_rnd.main([
        "--dataset_path", hopper_random_file, "--output_dir", str(tmp_path), "--run_name", "smoke",
        "--num_epochs", "3", "--updates_per_epoch", "4", "--eval_every", "2", "--eval_episodes", "1",
        "--wandb_mode", "disabled", "--sac_rnd.hidden_dim", "16", "--sac_rnd.num_layers", "1",
        "--sac_rnd.batch_size", "32", "--sac_rnd.rnd_hidden_dim", "16", "--sac_rnd.rnd_embedding_dim", "8",
        "--sac_rnd.rnd_num_layers", "1"])  # one seed and one layer: vmapped and deeper inits compile slowly
    folder = tmp_path / "smoke"
    scores = json.loads((folder / "final_scores.json").read_text())
    assert scores["seeds"] == [0] and scores["updates"] == 12
    assert np.all(np.isfinite(scores["normalized_score"]["per_seed"])) and np.isfinite(scores["return"]["mean"])
    assert summary["normalized_score"] == scores["normalized_score"]
    records = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in records if "rnd_loss" in r] == [1]
    assert [r["epoch"] for r in records if "critic_loss" in r] == [2, 3]
    assert [r["epoch"] for r in records if "eval/normalized_score" in r] == [2, 3]
    assert (folder / "actor_seed0.npz").exists() and (folder / "checkpoint.msgpack").exists()
