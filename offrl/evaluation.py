"""Evaluation of all seeds' deterministic policies in Gymnasium, stepped together.

Seeds x episodes environments step side by side, one jitted policy call per step for the whole batch. Episode j of
every seed resets with seed `eval_seed + j`, so every seed and every evaluation faces the same start states.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from offrl.datasets import StateNormalizer
from offrl.envs import EnvSpec, make_env, normalized_score
from offrl.seeds import jit_seeds, padded_rows


class Evaluator:
    def __init__(self, spec: EnvSpec, act: Callable, normalizer: StateNormalizer, num_seeds: int,
                 episodes: int, eval_seed: int = 0, seed_loop: bool = False):
        """`act(policy_params, normalised_obs [E, obs_dim]) -> actions [E, action_dim]` for one seed; `seed_loop`
        as the training programs run the seeds (offrl/seeds.py)."""
        self.spec, self.num_seeds, self.episodes, self.eval_seed = spec, num_seeds, episodes, eval_seed
        self.envs = [make_env(spec) for _ in range(num_seeds * episodes)]
        mean, std = jnp.asarray(normalizer.mean), jnp.asarray(normalizer.std)
        self._act = jit_seeds(lambda params, obs: act(params, (obs - mean) / std), loop=seed_loop)
        # Acting runs the padded seed axis as training does, so a seed acts as it does beside any others.
        self._rows = padded_rows(num_seeds)
        self._real_rows = np.arange(num_seeds)

    def returns(self, policy_params) -> np.ndarray:
        """Undiscounted returns [num_seeds, episodes] of the policies stacked along their first axis."""
        n = len(self.envs)
        obs = np.stack([env.reset(seed=self.eval_seed + i % self.episodes)[0] for i, env in enumerate(self.envs)])
        obs = obs.astype(np.float32)
        done = np.zeros(n, bool)
        total = np.zeros(n)
        # Padded once per evaluation: per-step gathers, run eagerly, took most of an evaluation's time on a CPU.
        params = jax.tree.map(lambda x: x[self._rows], policy_params)
        while not done.all():
            padded = self._act(params, obs.reshape(self.num_seeds, self.episodes, -1)[self._rows])
            actions = np.asarray(padded)[self._real_rows].reshape(n, -1)
            for i in np.flatnonzero(~done):
                next_obs, reward, terminated, truncated, _ = self.envs[i].step(actions[i])
                obs[i] = next_obs
                total[i] += reward
                done[i] = terminated or truncated
        return total.reshape(self.num_seeds, self.episodes)

    def __call__(self, policy_params) -> dict[str, np.ndarray]:
        returns = self.returns(policy_params)
        scores = normalized_score(self.spec, returns)
        return {"return": returns.mean(1), "normalized_score": scores.mean(1)}

    def close(self) -> None:
        for env in self.envs:
            env.close()


class MJXEvaluator(Evaluator):
    """The same evaluation in MuJoCo MJX (offrl/mjx_envs.py): every seed's episodes in one jitted program, a
    `lax.scan` over the time limit with finished episodes masked, from Gymnasium's start state of each episode seed."""

    def __init__(self, spec: EnvSpec, act: Callable, normalizer: StateNormalizer, num_seeds: int,
                 episodes: int, eval_seed: int = 0, seed_loop: bool = False, max_steps: int | None = None):
        from offrl.mjx_envs import episode_returns, make_mjx_env, reset_state

        self.spec, self.num_seeds, self.episodes, self.eval_seed = spec, num_seeds, episodes, eval_seed
        env = make_mjx_env(spec)
        qpos, qvel = map(np.stack, zip(*[reset_state(env, eval_seed + j) for j in range(episodes)]))
        mean, std = jnp.asarray(normalizer.mean), jnp.asarray(normalizer.std)

        def seed_returns(params):
            return episode_returns(env, lambda obs, _: act(params, (obs - mean) / std), qpos, qvel,
                                   max_steps or spec.max_episode_steps)

        self._returns = jit_seeds(seed_returns, loop=seed_loop)
        self._rows = padded_rows(num_seeds)

    def returns(self, policy_params) -> np.ndarray:
        padded = jax.tree.map(lambda x: x[self._rows], policy_params)
        return np.asarray(self._returns(padded), np.float64)[:self.num_seeds]

    def close(self) -> None:
        pass
