"""TD3+BC's losses, target, init and update schedule against values computed by hand in numpy, and a smoke run."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from algorithms import rebrac, td3_bc
from algorithms.td3_bc import TD3BC, TD3BCParams
from offrl.networks import actor_layers
from offrl.run_dir import load_config, read_checkpoint
from tests.reference import np_actor, np_critics, random_transitions, tree_equal, with_moved_targets

OBS, ACT, HIDDEN = 3, 2, 8
P = TD3BCParams(hidden_dim=HIDDEN, batch_size=16, alpha=1.7, gamma=0.9)


def fixed_batch(n=16, seed=0):
    return random_transitions(n, OBS, ACT, seed)


@pytest.fixture
def setup():
    ac = TD3BC.create(P, ACT)
    return ac, with_moved_targets(ac.init(jax.random.PRNGKey(0), OBS, ACT)), fixed_batch()


def test_defaults_are_corls():
    p = TD3BCParams()
    assert (p.actor_lr, p.critic_lr, p.hidden_dim, p.num_layers, p.batch_size) == (3e-4, 3e-4, 256, 2, 256)
    assert (p.gamma, p.tau, p.policy_noise, p.noise_clip, p.policy_freq, p.alpha) == (0.99, 5e-3, 0.2, 0.5, 2, 2.5)
    # The per-dataset files have no td3_bc section: the defaults apply, the other sections are skipped.
    config = load_config(td3_bc.TD3BCConfig, "td3_bc", ["--config", "configs/hopper_medium.yaml"])
    assert config.dataset == "hopper-medium-v2" and config.td3_bc == p and config.normalize_states
    assert (config.num_epochs, config.updates_per_epoch) == (1000, 1000)


def test_init_is_pytorch_default_in_every_layer(setup):
    """Kernel and bias uniform in +-1/sqrt(fan_in) for every layer, the output layer included (not 1e-3)."""
    _, state, _ = setup
    critics = state.critic.params["params"]["VmapCritic_0"]["MLP_0"]
    assert not any(k.startswith("LayerNorm") for k in critics)
    layers = {"actor": actor_layers(state.actor.params),
              "critic": [(critics[f"Dense_{i}"]["kernel"], critics[f"Dense_{i}"]["bias"]) for i in range(3)]}
    for name, fan_ins in [("actor", [OBS, HIDDEN, HIDDEN]), ("critic", [OBS + ACT, HIDDEN, HIDDEN])]:
        assert len(layers[name]) == 3  # two hidden layers and the output
        for (kernel, bias), fan_in in zip(layers[name], fan_ins):
            bound = 1 / np.sqrt(fan_in)
            for x in (np.asarray(kernel), np.asarray(bias)):
                assert np.abs(x).max() <= bound and np.abs(x).max() > 0.3 * bound, (name, fan_in)
    assert np.abs(layers["actor"][-1][0]).max() > 1e-2 and np.abs(layers["critic"][-1][1]).max() > 1e-2
    assert not np.allclose(critics["Dense_0"]["kernel"][0], critics["Dense_0"]["kernel"][1])  # independent critics


def test_critic_target_and_loss_by_hand(setup):
    ac, state, b = setup
    key = jax.random.PRNGKey(7)
    target = np.asarray(ac.critic_target(state, b, key))
    noise = np.clip(0.2 * np.asarray(jax.random.normal(key, (16, ACT))), -0.5, 0.5)
    next_a = np.clip(np_actor(state.actor.target_params, b.next_observations) + noise, -1, 1)
    next_q = np_critics(state.critic.target_params, b.next_observations, next_a, False).min(0)
    expected = b.rewards + 0.9 * (1 - b.dones) * next_q
    np.testing.assert_allclose(target, expected, rtol=1e-4, atol=1e-5)
    # No BC term in the target: the data's next actions do not enter it.
    moved = np.asarray(ac.critic_target(state, b._replace(next_actions=-b.next_actions), key))
    np.testing.assert_array_equal(moved, target)

    loss, info = ac.critic_loss(state.critic.params, b, jnp.asarray(expected, jnp.float32))
    q = np_critics(state.critic.params, b.observations, b.actions, False)
    np.testing.assert_allclose(loss, ((q[0] - expected) ** 2).mean() + ((q[1] - expected) ** 2).mean(), rtol=1e-4)
    np.testing.assert_allclose(info["q_mean"], q.mean(), rtol=1e-4, atol=1e-6)


def test_actor_loss_by_hand(setup):
    ac, state, b = setup
    loss, info = ac.actor_loss(state.actor.params, state.critic.params, b)
    pi = np_actor(state.actor.params, b.observations)
    q = np_critics(state.critic.params, b.observations, pi, False)
    lmbda = 1.7 / np.abs(q[0]).mean()
    expected = -lmbda * q[0].mean() + ((pi - b.actions) ** 2).mean()  # MSE over batch and action dims
    np.testing.assert_allclose(loss, expected, rtol=1e-4)
    np.testing.assert_allclose(info["lambda"], lmbda, rtol=1e-4)
    np.testing.assert_allclose(info["bc_mse"], ((pi - b.actions) ** 2).mean(), rtol=1e-4)
    # Q1, not the minimum of the two critics (ReBRAC's): that would give another lambda here.
    assert not np.isclose(1.7 / np.abs(q.min(0)).mean(), lmbda, rtol=1e-3)


def test_lambda_is_not_differentiated(setup):
    """The gradient of the actor loss is dBC - lambda * dQ1 with lambda held constant."""
    ac, state, b = setup
    grads = jax.grad(lambda p: ac.actor_loss(p, state.critic.params, b)[0])(state.actor.params)
    lmbda = float(ac.actor_loss(state.actor.params, state.critic.params, b)[1]["lambda"])

    def fixed_lambda_loss(p):
        pi = ac.actor.apply(p, b.observations)
        return -lmbda * ac.critic.apply(state.critic.params, b.observations, pi)[0].mean() + jnp.mean(
            (pi - b.actions) ** 2)

    expected = jax.grad(fixed_lambda_loss)(state.actor.params)
    jax.tree.map(lambda g, e: np.testing.assert_allclose(g, e, rtol=1e-4, atol=1e-7), grads, expected)


def test_update_schedule_actor_and_targets_after_every_second_critic_update(setup):
    """CORL's TD3+BC counts updates from 1: a critic-only update, then critic, actor and targets."""
    ac, state, _ = setup
    batches = jax.tree.map(lambda *x: jnp.stack(x), fixed_batch(seed=1), fixed_batch(seed=2))
    key, k0, k1 = jax.random.split(state.key, 3)
    s = state._replace(key=key)
    s, _ = ac.update_critic(s, jax.tree.map(lambda x: x[0], batches), k0)
    assert tree_equal(s.actor, state.actor) and tree_equal(s.critic.target_params, state.critic.target_params)
    s, info_second = ac.update_critic(s, jax.tree.map(lambda x: x[1], batches), k1)
    after_critics = s
    s, _ = ac.update_actor(s, jax.tree.map(lambda x: x[1], batches))
    got, info = ac.update_group(state, batches)
    assert tree_equal(got, s)
    assert not tree_equal(s.actor.params, state.actor.params)
    assert not tree_equal(s.actor.target_params, state.actor.target_params)
    expected = jax.tree.map(lambda p, t: P.tau * p + (1 - P.tau) * t, after_critics.critic.params,
                            state.critic.target_params)
    jax.tree.map(lambda a, e: np.testing.assert_allclose(a, e, rtol=1e-6), s.critic.target_params, expected)
    assert float(info["critic_loss"]) == float(info_second["critic_loss"])  # metrics of the full update


def test_epoch_must_hold_whole_groups(setup):
    with pytest.raises(ValueError, match="multiple of td3_bc.policy_freq"):
        rebrac.make_epoch(setup[0], 5)


def test_main_smoke_run(tmp_path, hopper_random_file):
    """2 epochs of 4 updates end to end. One seed: the seed vmap is shared code (tests/test_rebrac.py) and doubles
    the compile time on CPU."""
    td3_bc.main(["--config", "configs/hopper_medium.yaml", "--dataset_path", hopper_random_file,
                 "--output_dir", str(tmp_path), "--run_name", "smoke", "--num_epochs", "2", "--updates_per_epoch",
                 "4", "--eval_every", "2", "--eval_episodes", "1", "--num_seeds", "1", "--wandb_mode", "disabled",
                 "--td3_bc.hidden_dim", "16", "--td3_bc.num_layers", "1",  # one hidden layer: compiles faster
                 "--td3_bc.batch_size", "32"])
    folder = tmp_path / "smoke"
    scores = json.loads((folder / "final_scores.json").read_text())
    assert scores["seeds"] == [0] and scores["updates"] == 8
    per_seed = scores["normalized_score"]["per_seed"]
    assert np.isfinite(per_seed).all() and len(per_seed) == 1
    assert np.isfinite(scores["normalized_score"]["mean"])
    records = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
    losses = [r for r in records if "critic_loss" in r]
    assert len(losses) == 2 and set(losses[0]) >= {"critic_loss", "actor_loss", "q_mean", "bc_mse", "lambda"}
    assert all(np.isfinite(r[k]).all() for r in losses for k in ("critic_loss", "actor_loss", "lambda"))
    # 8 critic updates and 4 actor updates: the Adam step counts of the final state say so.
    state = read_checkpoint(folder / "checkpoint.msgpack")["state"]
    assert state["critic"]["opt_state"]["0"]["count"].tolist() == [8]
    assert state["actor"]["opt_state"]["0"]["count"].tolist() == [4]
    assert (folder / "actor_seed0.npz").exists() and "td3_bc:" in (folder / "config.yaml").read_text()
