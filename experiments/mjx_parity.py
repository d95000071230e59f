"""Do the MJX tasks give Gymnasium's returns? Mean return and its standard error per environment and policy, over
the same episode seeds in Gymnasium (MuJoCo C) and in MJX (offrl/mjx_envs.py), printed as a markdown table.

    python experiments/mjx_parity.py --envs hopper walker2d halfcheetah --episodes 50 \
        --policies random sac_{env}.npz tqc_{env}.npz runs/<run>/actor_seed0.npz

`{env}` in a path becomes the environment's name; a policy that is missing or does not fit an environment is
skipped there. SAC/TQC policies act deterministically (tanh of the mean), project actors as they evaluate, and
`random` draws uniform actions, in each backend from its own generator (only the distributions match). Episode j
starts from Gymnasium's reset(seed=j) in both. "in s.e." is |difference| / sqrt(se_gym^2 + se_mjx^2): the two
agree when it is at most 2. The first table is, per environment, the largest observation difference over the first
20 steps of one episode under the same uniform random actions, before the trajectories drift apart.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from offrl.cli import HelpFormatter
from offrl.envs import env_spec, make_env
from offrl.mjx_envs import episode_returns, initial_data, make_mjx_env, reset_state, step
from offrl.policies import TanhGaussianPolicy, jax_policy, load_policy


def gymnasium_returns(spec, policy, episodes: int) -> np.ndarray:
    env, returns = make_env(spec), []
    for j in range(episodes):
        obs, _ = env.reset(seed=j)
        rng, total, done = np.random.default_rng(j), 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(obs, rng))
            total, done = total + reward, terminated or truncated
        returns.append(total)
    return np.array(returns)


def mjx_returns(env, act, weights, episodes: int) -> np.ndarray:
    qpos, qvel = map(np.stack, zip(*[reset_state(env, j) for j in range(episodes)]))
    steps = env.spec.max_episode_steps

    @jax.jit
    def run(weights, qpos, qvel, keys):
        step_keys = jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, steps))(keys), 0, 1)  # episode j's, per step
        act_all = jax.vmap(lambda obs, key: act(weights, obs.astype(jnp.float32), key))
        return episode_returns(env, act_all, qpos, qvel, steps, step_keys)

    return np.asarray(run(weights, qpos, qvel, jax.random.split(jax.random.PRNGKey(0), episodes)), np.float64)


def first_steps_deviation(spec, steps: int = 20) -> float:
    env, gym_env = make_mjx_env(spec), make_env(spec)
    gym_env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, spec.action_dim))

    def one_step(data, action):
        data, obs, _, _ = step(env, data, action)
        return data, obs

    run = jax.jit(lambda q, v, a: jax.lax.scan(one_step, initial_data(env, q, v), a)[1])
    ours = np.asarray(run(*reset_state(env, 0), jnp.asarray(actions, jnp.float32)))
    return max(float(np.abs(ours[t] - gym_env.step(a)[0]).max()) for t, a in enumerate(actions))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["hopper", "walker2d", "halfcheetah"])
    parser.add_argument("--policies", nargs="+", default=["random"], help="random or .npz paths ({env} expands)")
    parser.add_argument("--episodes", type=int, default=50)
    args = parser.parse_args(argv)
    device = jax.devices()[0]
    print(f"device: {device.platform} {device.device_kind}; {args.episodes} episodes per row\n")
    print("| env | largest observation difference, first 20 steps |\n|---|--:|")
    for name in args.envs:
        print(f"| {name} | {first_steps_deviation(env_spec(name)):.1e} |", flush=True)
    print("\n| env | policy | Gymnasium | MJX | difference | in s.e. | MJX s, compiling included |\n"
          "|---|---|--:|--:|--:|--:|--:|")
    for name in args.envs:
        spec, env = env_spec(name), make_mjx_env(env_spec(name))
        for template in args.policies:
            path = template.replace("{env}", name)
            if path != "random" and not os.path.exists(path):
                continue
            try:
                policy = load_policy(path, spec.obs_dim, spec.action_dim)
            except ValueError:  # a policy of another environment's shapes
                continue
            if isinstance(policy, TanhGaussianPolicy):
                policy.deterministic = True
            gym = gymnasium_returns(spec, policy, args.episodes)
            started = time.perf_counter()
            ours = mjx_returns(env, *jax_policy(policy), args.episodes)
            seconds = time.perf_counter() - started
            se = lambda x: x.std(ddof=1) / np.sqrt(len(x))
            gap = abs(gym.mean() - ours.mean()) / np.hypot(se(gym), se(ours))
            print(f"| {name} | {os.path.basename(path)} | {gym.mean():.1f} +/- {se(gym):.1f} | {ours.mean():.1f} +/- "
                  f"{se(ours):.1f} | {ours.mean() - gym.mean():+.1f} | {gap:.2f} | {seconds:.0f} |", flush=True)


if __name__ == "__main__":
    main()
