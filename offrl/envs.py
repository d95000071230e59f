"""The D4RL gym-mujoco tasks, their Gymnasium counterparts and D4RL's score normalisation."""

from __future__ import annotations

import re
from dataclasses import dataclass


@dataclass(frozen=True)
class EnvSpec:
    name: str  # D4RL's short name: "hopper"
    gym_id: str  # the Gymnasium MDP that matches D4RL's v2 environment
    obs_dim: int
    action_dim: int
    random_score: float  # D4RL reference returns for the normalised score
    expert_score: float
    max_episode_steps: int = 1000  # Gymnasium's time limit (TimeLimit) on these tasks


ENV_SPECS = {
    "hopper": EnvSpec("hopper", "Hopper-v4", 11, 3, -20.272305, 3234.3),
    "halfcheetah": EnvSpec("halfcheetah", "HalfCheetah-v4", 17, 6, -280.178953, 12135.0),
    "walker2d": EnvSpec("walker2d", "Walker2d-v4", 17, 6, 1.629008, 4592.3),
}
DATASET_TYPES = ("random", "medium", "medium-replay", "medium-expert", "expert", "full-replay")
_D4RL_NAME = re.compile(r"^(?P<env>[a-z0-9]+)-(?P<type>[a-z-]+)-v(?P<version>\d+)$")


def env_spec(name: str) -> EnvSpec:
    """Look up an environment by D4RL short name ("hopper") or Gymnasium id of any version ("Hopper-v5")."""
    base = name.lower().split("-v")[0]
    for spec in ENV_SPECS.values():
        if base in (spec.name, spec.gym_id.lower().split("-v")[0]):
            return spec
    raise ValueError(
        f"unknown environment {name!r}: expected one of {sorted(ENV_SPECS)} "
        f"or their Gymnasium ids {[s.gym_id for s in ENV_SPECS.values()]}"
    )


def parse_dataset_name(dataset: str) -> tuple[EnvSpec, str, str]:
    """Split a D4RL gym-mujoco name such as "hopper-medium-replay-v2" into (spec, type, version)."""
    match = _D4RL_NAME.match(dataset)
    if not match or match["env"] not in ENV_SPECS or match["type"] not in DATASET_TYPES:
        raise ValueError(
            f"unknown dataset name {dataset!r}: expected '<env>-<type>-v2' with env in {sorted(ENV_SPECS)} "
            f"and type in {list(DATASET_TYPES)} (e.g. 'hopper-medium-v2'), or set dataset_path to a file"
        )
    return ENV_SPECS[match["env"]], match["type"], "v" + match["version"]


def normalized_score(spec: EnvSpec, episode_return):
    """D4RL's normalised score x 100: 0 is the random policy, 100 the expert."""
    return 100.0 * (episode_return - spec.random_score) / (spec.expert_score - spec.random_score)


# MuJoCo 4 deprecates this attribute of Gymnasium's half_cheetah.xml, and says so once per environment compiled.
_KNOWN_MODEL_WARNINGS = ("compiler attribute 'settotalmass' is deprecated",)


def _print_model_warning(message: str) -> None:
    import sys

    if not message.startswith(_KNOWN_MODEL_WARNINGS):
        print(f"WARNING: {message}\n", file=sys.stderr, flush=True)  # MuJoCo's own format


def quiet_known_model_warnings() -> None:
    """Leave out MuJoCo's known warnings about the installed task files; every other warning is printed."""
    import mujoco

    mujoco.set_mju_user_warning(_print_model_warning)


def make_env(spec: EnvSpec):
    import warnings

    import gymnasium as gym  # imported late: MuJoCo is needed only where environments are stepped

    quiet_known_model_warnings()
    with warnings.catch_warnings():  # Gymnasium deprecates v4 in favour of v5; v4 is D4RL's MDP
        warnings.simplefilter("ignore")
        return gym.make(spec.gym_id)



def terminated(spec: EnvSpec, next_obs):
    """Gymnasium v4's termination rule on raw observations (works on numpy and JAX arrays, batched).

    Hopper: unhealthy when |obs[1:]| >= 100, height obs[0] <= 0.7 or |angle obs[1]| >= 0.2. Walker2d: height
    outside (0.8, 2.0) or angle outside (-1, 1). HalfCheetah never terminates. Non-finite states terminate.
    """
    import jax.numpy as jnp

    finite = jnp.all(jnp.isfinite(next_obs), axis=-1)
    height, angle = next_obs[..., 0], next_obs[..., 1]
    if spec.name == "hopper":
        healthy = (jnp.all(jnp.abs(next_obs[..., 1:]) < 100.0, axis=-1) & (height > 0.7) & (jnp.abs(angle) < 0.2))
    elif spec.name == "walker2d":
        healthy = (height > 0.8) & (height < 2.0) & (angle > -1.0) & (angle < 1.0)
    else:
        healthy = jnp.ones(next_obs.shape[:-1], bool)
    return ~(finite & healthy)
