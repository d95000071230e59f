"""ReBRAC's losses, target and update schedule against values computed by hand in numpy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from algorithms.rebrac import ActorCritic, ReBRACConfig, ReBRACParams, make_algorithm, make_epoch
from offrl.seeds import jit_seeds, padded_rows, seed_keys
from tests.reference import np_actor, np_critics, random_transitions, tree_equal, with_moved_targets

OBS, ACT = 3, 2
P = ReBRACParams(hidden_dim=8, num_layers=2, batch_size=16, actor_bc_coef=0.3, critic_bc_coef=0.7, gamma=0.9)


def fixed_batch(n=16, seed=0):
    return random_transitions(n, OBS, ACT, seed)


@pytest.fixture
def setup():
    ac = ActorCritic.create(P, ACT)
    return ac, with_moved_targets(ac.init(jax.random.PRNGKey(0), OBS, ACT)), fixed_batch()


def test_init_follows_corl(setup):
    _, state, _ = setup
    mlp = state.actor.params["params"]["MLP_0"]
    np.testing.assert_array_equal(mlp["Dense_0"]["bias"], np.float32(0.1))
    assert np.abs(mlp["Dense_0"]["kernel"]).max() <= 1 / np.sqrt(OBS)
    assert np.abs(mlp["Dense_1"]["kernel"]).max() <= 1 / np.sqrt(8)
    assert np.abs(mlp["Dense_2"]["kernel"]).max() <= 1e-3 and np.abs(mlp["Dense_2"]["bias"]).max() <= 1e-3
    critic = state.critic.params["params"]["VmapCritic_0"]["MLP_0"]
    assert np.abs(critic["Dense_2"]["kernel"]).max() <= 3e-3
    assert not np.allclose(critic["Dense_0"]["kernel"][0], critic["Dense_0"]["kernel"][1])  # independent critics


def test_critic_target_and_loss_by_hand(setup):
    ac, state, b = setup
    key = jax.random.PRNGKey(7)
    target = np.asarray(ac.critic_target(state, b, key))
    noise = np.clip(0.2 * np.asarray(jax.random.normal(key, (16, ACT))), -0.5, 0.5)
    next_a = np.clip(np_actor(state.actor.target_params, b.next_observations) + noise, -1, 1)
    next_q = np_critics(state.critic.target_params, b.next_observations, next_a, True).min(0)
    penalty = ((next_a - b.next_actions) ** 2).sum(-1)
    expected = b.rewards + 0.9 * (1 - b.dones) * (next_q - 0.7 * penalty)
    np.testing.assert_allclose(target, expected, rtol=1e-4, atol=1e-5)

    loss, info = ac.critic_loss(state.critic.params, b, jnp.asarray(expected, jnp.float32))
    q = np_critics(state.critic.params, b.observations, b.actions, True)
    np.testing.assert_allclose(loss, ((q - expected) ** 2).mean(1).sum(), rtol=1e-4)
    np.testing.assert_allclose(info["q_mean"], q.mean(), rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("normalize_q", [True, False])
def test_actor_loss_by_hand(setup, normalize_q):
    _, state, b = setup
    ac = ActorCritic.create(ReBRACParams(**{**P.__dict__, "normalize_q": normalize_q}), ACT)
    loss, info = ac.actor_loss(state.actor.params, state.critic.params, b)
    pi = np_actor(state.actor.params, b.observations)
    q = np_critics(state.critic.params, b.observations, pi, True).min(0)
    lmbda = 1 / np.abs(q).mean() if normalize_q else 1.0
    expected = np.mean(0.3 * ((pi - b.actions) ** 2).sum(-1) - lmbda * q)
    np.testing.assert_allclose(loss, expected, rtol=1e-4)
    np.testing.assert_allclose(info["lambda"], lmbda, rtol=1e-4)


def test_lambda_is_not_differentiated(setup):
    """The gradient of the actor loss is beta1 * dBC - lambda * dQ with lambda held constant."""
    ac, state, b = setup
    grads = jax.grad(lambda p: ac.actor_loss(p, state.critic.params, b)[0])(state.actor.params)
    _, info = ac.actor_loss(state.actor.params, state.critic.params, b)
    lmbda = float(info["lambda"])

    def fixed_lambda_loss(p):
        pi = ac.actor.apply(p, b.observations)
        q = ac.critic.apply(state.critic.params, b.observations, pi).min(0)
        return jnp.mean(0.3 * jnp.sum((pi - b.actions) ** 2, -1) - lmbda * q)

    expected = jax.grad(fixed_lambda_loss)(state.actor.params)
    jax.tree.map(lambda g, e: np.testing.assert_allclose(g, e, rtol=1e-4, atol=1e-7), grads, expected)


def test_update_schedule_actor_and_targets_every_second_update(setup):
    ac, state, _ = setup
    batches = jax.tree.map(lambda *x: jnp.stack(x), fixed_batch(seed=1), fixed_batch(seed=2))
    key, k0, k1 = jax.random.split(state.key, 3)
    # By hand: critic, actor, targets on the first batch, then a critic-only update on the second.
    s = state._replace(key=key)
    s, _ = ac.update_critic(s, jax.tree.map(lambda x: x[0], batches), k0)
    after_first_critic = s
    s, _ = ac.update_actor(s, jax.tree.map(lambda x: x[0], batches))
    after_actor = s
    s, _ = ac.update_critic(s, jax.tree.map(lambda x: x[1], batches), k1)
    got, _ = ac.update_group(state, batches)
    assert tree_equal(got.critic.params, s.critic.params) and tree_equal(got.actor.params, s.actor.params)
    # The critic-only update leaves actor and both targets alone; the full one moves all of them.
    assert tree_equal(s.actor, after_actor.actor) and tree_equal(s.critic.target_params,
                                                                  after_actor.critic.target_params)
    assert not tree_equal(after_actor.actor.params, state.actor.params)
    assert not tree_equal(after_actor.actor.target_params, state.actor.target_params)
    assert not tree_equal(after_actor.critic.target_params, after_first_critic.critic.target_params)
    # Polyak: target' = tau * online + (1 - tau) * target.
    expected = jax.tree.map(lambda p, t: P.tau * p + (1 - P.tau) * t, after_first_critic.critic.params,
                            state.critic.target_params)
    jax.tree.map(lambda a, e: np.testing.assert_allclose(a, e, rtol=1e-6), after_actor.critic.target_params,
                 expected)


def test_epoch_counts_updates(setup):
    """An epoch of 6 updates makes 3 actor updates: the actor's Adam count says so."""
    ac, state, _ = setup
    data = jax.device_put(fixed_batch(64, seed=3))
    new_state, info = jax.jit(make_epoch(ac, 6))(state, data)
    assert int(new_state.actor.opt_state[0].count) == 3 and int(new_state.critic.opt_state[0].count) == 6
    assert set(info) >= {"critic_loss", "actor_loss", "q_mean", "bc_mse", "lambda"}
    with pytest.raises(ValueError, match="multiple of rebrac.policy_freq"):
        make_epoch(ac, 5)


def test_vmapped_seed_equals_single_run():
    data = jax.device_put(fixed_batch(256, seed=4))
    outcomes = {}
    for seed, num_seeds in [(0, 3), (1, 1)]:
        config = ReBRACConfig(seed=seed, num_seeds=num_seeds, updates_per_epoch=4, rebrac=P)
        algo = make_algorithm(config, OBS, ACT)
        state = jax.jit(jax.vmap(algo.init))(seed_keys(config))
        epoch = jax.jit(jax.vmap(algo.epoch, in_axes=(0, None)))
        for _ in range(3):
            state, info = epoch(state, data)
        outcomes[num_seeds] = (state, info)
    vmapped, single = outcomes[3], outcomes[1]
    jax.tree.map(lambda v, s: np.testing.assert_allclose(v[1], s[0], rtol=2e-5, atol=1e-6), vmapped, single)
    # and the seeds really differ from each other
    assert not np.allclose(vmapped[1]["critic_loss"][0], vmapped[1]["critic_loss"][1])


def test_seed_trains_to_same_bits_at_every_seed_count(loop=True):
    """Seed 0 and seed 2 after two epochs, bit for bit, whether 1, 2, 3, 4 or 8 seeds train together. With the
    seeds vmapped instead (loop=False) XLA's CPU dot rounds by the seed axis's length: seed 0 differs at 4 seeds."""
    params = ReBRACParams(hidden_dim=16, num_layers=2, batch_size=32)
    config = ReBRACConfig(seed=0, num_seeds=8, updates_per_epoch=2, rebrac=params)
    algo = make_algorithm(config, 11, 3)
    data = jax.device_put(random_transitions(256, 11, 3, 5))
    init, epoch = jit_seeds(algo.init, loop=loop), jit_seeds(algo.epoch, in_axes=(0, None), loop=loop)
    keys = seed_keys(config)
    seen = {}
    for num_seeds in (1, 2, 3, 4, 8):
        state = init(keys[padded_rows(num_seeds)])
        state, info = epoch(*epoch(state, data)[:1], data)
        for seed in (0, 2)[:1 + (num_seeds > 2)]:
            got = jax.tree.map(lambda x, k=seed: np.asarray(x[k]), (state, info))
            if seed in seen:
                assert tree_equal(got, seen[seed]), f"seed {seed} at {num_seeds} seeds differs from fewer seeds"
            seen[seed] = got
