"""The MJX tasks against Gymnasium's (MuJoCo C): the same start states, the same steps to float32 rounding, the
same rewards and terminations, and an evaluator whose returns are Gymnasium's."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from offrl.datasets import StateNormalizer
from offrl.envs import ENV_SPECS, make_env
from offrl.evaluation import MJXEvaluator
from offrl.mjx_envs import initial_data, make_mjx_env, observe, reset_state, step


@pytest.mark.parametrize("name", sorted(ENV_SPECS))
def test_reset_states_are_gymnasiums(name):
    spec = ENV_SPECS[name]
    env, gym_env = make_mjx_env(spec), make_env(spec)
    for seed in (0, 7):
        obs, _ = gym_env.reset(seed=seed)
        qpos, qvel = reset_state(env, seed)
        np.testing.assert_array_equal(qpos, gym_env.unwrapped.data.qpos)
        np.testing.assert_array_equal(qvel, gym_env.unwrapped.data.qvel)
        # reset's mj_forward leaves qpos and qvel as they are, so the layout is checked without compiling MJX
        np.testing.assert_allclose(observe(env, SimpleNamespace(qpos=qpos, qvel=qvel)), obs, atol=1e-12)


HOPPER_ACTIONS = np.random.default_rng(0).uniform(-1, 1, (60, ENV_SPECS["hopper"].action_dim))


@pytest.fixture(scope="module")
def hopper_rollout():
    """60 random actions from reset seed 3, traced once (MJX's step is slow to trace): the steps test runs the
    program, the precision test reads it."""
    env = make_mjx_env(ENV_SPECS["hopper"])

    def one_step(data, action):
        data, *out = step(env, data, action)
        return data, out

    rollout = jax.jit(lambda qpos, qvel, actions: jax.lax.scan(one_step, initial_data(env, qpos, qvel), actions)[1])
    return rollout.lower(*reset_state(env, 3), jnp.asarray(HOPPER_ACTIONS))


def test_hopper_steps_as_mujoco_c_until_it_falls(hopper_rollout):
    """Random actions make the hopper fall within a few dozen steps: every observation until then within 1e-4 of
    Gymnasium's (float32 against float64), rewards within 1e-3, and the same step terminates."""
    spec = ENV_SPECS["hopper"]
    env, gym_env = make_mjx_env(spec), make_env(spec)
    gym_env.reset(seed=3)
    obs, rewards, ended = map(np.asarray, hopper_rollout.compile()(*reset_state(env, 3), jnp.asarray(HOPPER_ACTIONS)))
    for t, action in enumerate(HOPPER_ACTIONS):
        gym_obs, gym_reward, gym_terminated, _, _ = gym_env.step(action)
        np.testing.assert_allclose(obs[t], gym_obs, atol=1e-4, err_msg=f"step {t}")
        assert abs(rewards[t] - gym_reward) < 1e-3 and ended[t] == gym_terminated, t
        if gym_terminated:
            break
    assert gym_terminated and t > 5


def test_the_evaluator_returns_gymnasiums_returns():
    """A fixed linear policy, 2 seeds x 3 episodes of at most 80 steps: episode j of each seed starts from seed
    eval_seed + j, an episode's return stops at its termination, and the returns are Gymnasium's."""
    spec = ENV_SPECS["hopper"]
    weights = np.random.default_rng(1).normal(0, 0.5, (2, spec.obs_dim, spec.action_dim)).astype(np.float32)
    act = lambda w, obs: jnp.tanh(obs @ w)
    evaluator = MJXEvaluator(spec, act, StateNormalizer.identity(spec.obs_dim), 2, 3, eval_seed=5, max_steps=80)
    got = evaluator.returns(jnp.asarray(weights))
    gym_env, expected, lengths = make_env(spec), np.zeros((2, 3)), []
    for k in range(2):
        for j in range(3):
            obs, _ = gym_env.reset(seed=5 + j)
            for t in range(80):
                obs, reward, terminated, _, _ = gym_env.step(np.tanh(obs.astype(np.float32) @ weights[k]))
                expected[k, j] += reward
                if terminated:
                    break
            lengths.append(t + 1)
    assert min(lengths) < 80  # some episode ended early, so the masking is exercised
    np.testing.assert_allclose(got, expected, rtol=2e-3, atol=0.05)


def test_the_physics_is_traced_at_full_float32_precision(hopper_rollout):
    # JAX lets a GPU run default-precision products in TF32; a CPU cannot show it in numbers, only in the program:
    # the reset's forward pass and every step's products, all in the rollout's program
    import re

    dots = re.findall(r"stablehlo\.dot_general .*", hopper_rollout.as_text())
    assert dots and all("precision = [HIGHEST, HIGHEST]" in dot for dot in dots)
