"""Evaluation of all seeds' deterministic policies in Gymnasium, stepped together.

Seeds x episodes environments step side by side, one jitted policy call per step for the whole batch. Episode j of
every seed resets with seed `eval_seed + j`, so every seed and every evaluation faces the same start states.
`python -m offrl.evaluation RUN [--eval_seed N] [--episodes N]` evaluates a finished run's saved actors again.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from offrl.cli import ExpectedError, HelpFormatter, run_main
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


def evaluate_saved(run_dir: Path, eval_seed: int | None = None, episodes: int | None = None) -> dict[int, float]:
    """{seed: mean D4RL-normalised score} of a run folder's final actors (`actor_seed<k>.npz`), each on episodes
    j = 0 .. episodes - 1 reset with seed eval_seed + j, as training evaluates (the run's own settings unless given)."""
    import yaml

    from offrl.datasets import load_arrays
    from offrl.policies import ProjectActor

    config_path = run_dir / "config.yaml"
    if not config_path.exists():
        raise ExpectedError(f"{run_dir} holds no config.yaml: give a run folder (a sweep's: one of its settings)")
    config = yaml.safe_load(config_path.read_text())
    actors = sorted(run_dir.glob("actor_seed*.npz"), key=lambda p: int(p.stem.removeprefix("actor_seed")))
    if not actors:
        raise ExpectedError(f"{run_dir} holds no actor_seed<k>.npz: they are written when a run ends")
    # the environment as training made it: named by the config, else by the dataset (a file's metadata, its version)
    spec = load_arrays(config.get("dataset", ""), config.get("dataset_path", ""), config.get("env", ""))[1]
    eval_seed = config["eval_seed"] if eval_seed is None else eval_seed
    episodes = config["eval_episodes"] if episodes is None else episodes
    env, scores = make_env(spec), {}
    for path in actors:
        with np.load(path) as weights:
            actor = ProjectActor(dict(weights))
        returns = episode_returns(lambda obs, actor=actor: actor(obs, None), env, eval_seed, episodes)
        scores[int(path.stem.removeprefix("actor_seed"))] = float(np.mean(normalized_score(spec, returns)))
    env.close()
    return scores


def episode_returns(act: Callable, env, eval_seed: int, episodes: int) -> np.ndarray:
    """Undiscounted returns of `act(obs) -> action`, one environment stepped alone, on episodes j = 0 .. episodes - 1
    reset with seed eval_seed + j."""
    returns = []
    for j in range(episodes):
        obs, _ = env.reset(seed=eval_seed + j)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(act(obs))
            total, done = total + reward, terminated or truncated
        returns.append(total)
    return np.array(returns)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description="Evaluate a run folder's final actors again, on the episodes of another eval_seed if asked "
                    "(python -m offrl.evaluation RUN [--eval_seed N] [--episodes N])", formatter_class=HelpFormatter)
    parser.add_argument("run", type=Path, help="a run folder (a sweep's: one of its settings' folders)")
    parser.add_argument("--eval_seed", type=int, help="episode j resets with eval_seed + j (default: the run's)")
    parser.add_argument("--episodes", type=int, help="episodes per seed (default: the run's eval_episodes)")
    args = parser.parse_args(argv)
    scores = evaluate_saved(args.run, args.eval_seed, args.episodes)
    for seed, score in scores.items():
        print(f"seed {seed}: {score:.4f}")
    values = np.array(list(scores.values()))
    print(f"mean {values.mean():.4f} +/- {values.std():.4f} (std over seeds)")


if __name__ == "__main__":
    run_main(main)
