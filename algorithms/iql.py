"""IQL: Implicit Q-Learning (Kostrikov et al., 2021), in JAX with vmapped seeds.

    python algorithms/iql.py --config configs/hopper_medium.yaml [--num_seeds 5] [--iql.iql_deterministic true]

Three fits from the dataset's own actions, never querying the policy off-data:
    V:     expectile regression, L_V = E[|tau - 1(u < 0)| u^2], u = min_i Q'_i(s, a) - V(s)  (tau: `iql_tau`)
    Q:     L_Q = mean_i E[(r + gamma (1 - done) V(s') - Q_i(s, a))^2] for both critics
    actor: advantage-weighted regression, L_pi = E[w (-log pi(a | s))], w = min(exp(beta (Q'(s, a) - V(s))), 100)
           (`beta` the inverse temperature; the deterministic variant uses w ||pi(s) - a||^2 instead)
then a Polyak update of the Q target. Evaluation acts with the actor's mean, tanh(MLP(s)).

Defaults are CORL's PyTorch IQL (corl-team/CORL, algorithms/offline/iql.py, and its Gym configs
configs/offline/iql/<env>/<dataset>_v2.yaml): iql_tau 0.7, beta 3.0, Polyak tau 0.005, gamma 0.99, batch 256, Adam
3e-4 for V, Q and the actor, the actor's learning rate cosine-annealed to 0 over all updates (num_epochs x
updates_per_epoch, 1M by default), two 256-unit ReLU hidden layers everywhere, a Gaussian actor with a tanh mean
and a state-independent log std (clipped to [-20, 2]), normalised states and raw rewards. CORL's per-dataset
exceptions are config fields, set in the dataset's YAML: hopper-medium and hopper-medium-replay use the
deterministic actor (`iql_deterministic: true`), rewards scaled by 1000 / (max - min episode return)
(`normalize_reward: true`) and Polyak tau 0.001 (`tau: 0.001`); hopper-medium-expert uses `beta: 6.0` and
`iql_tau: 0.5`. Every other Gym dataset keeps the defaults. tests/test_corl_settings.py checks all 18 datasets.

Choices:
- Update order is CORL's, and so are the networks each loss reads: V(s') for the Q target and V(s) in the
  advantage are the V network *before* this step's V update, and the advantage uses the Q target before this
  step's Polyak update (CORL computes both before its optimiser steps). The three losses therefore read only the
  step's starting state; the Polyak update comes last.
- Networks use PyTorch's default nn.Linear initialisation (kernel and bias uniform in +-1/sqrt(fan_in)), as CORL's
  IQL does (offrl.networks with torch_init, not its CORL-JAX default); the actor's initial log std is 0.
- The reward scale (where `normalize_reward` is on) uses `Dataset.episode_returns`: episodes end at the file's
  terminal or time-out flags, the time-out step's reward counts, and a cut final episode counts too. CORL's
  return_reward_range instead splits D4RL's qlearning_dataset (time-out steps already dropped) at terminals or
  every 1000 transitions, so after a time-out its episodes are shifted by a step or more into the next one, and it
  leaves out the unfinished last episode. The extremes then differ by a few steps' rewards, or by more when the cut
  last episode is the extreme one. The scale is written to the run's extra.json.
- The actor's dropout (CORL's `actor_dropout`, None in every locomotion config) is left out.
"""

from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from offrl.cli import run_main
from offrl.datasets import DatasetError, Transitions
from offrl.networks import MLP, CriticEnsemble, Learner
from offrl.replay import uniform_epoch
from offrl.run_dir import load_config
from offrl.sweep import float_sweep
from offrl.train_config import TrainConfig, at_least, check_td_learning, in_range, positive_finite
from offrl.training import Algorithm, load_training_data, train

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
MAX_EPISODE_STEPS = 1000  # CORL's reward scale: rewards x 1000 / (max return - min return)


@dataclass
class IQLParams:
    actor_lr: float = 3e-4  # cosine-annealed to 0 over num_epochs x updates_per_epoch updates
    critic_lr: float = 3e-4  # both Q networks
    value_lr: float = 3e-4
    hidden_dim: int = 256
    num_layers: int = 2  # hidden layers of actor, critics and value network
    num_critics: int = 2
    batch_size: int = 256
    gamma: float = 0.99
    tau: float = 5e-3  # Polyak rate of the Q target
    iql_tau: float = 0.7  # tau: the expectile of the V regression
    beta: float = 3.0  # beta: inverse temperature of the advantage weights
    max_weight: float = 100.0  # advantage weights exp(beta A) are clipped here (CORL's EXP_ADV_MAX)
    iql_deterministic: bool = False  # tanh-MLP actor with advantage-weighted MSE instead of the Gaussian
    normalize_reward: bool = False  # true: rewards x 1000 / (max - min episode return of the dataset)

    def validate(self) -> None:
        check_td_learning(self, ("actor_lr", "critic_lr", "value_lr"))
        at_least(self, "num_critics", 1)
        in_range(self, "iql_tau", 0, 1, low_open=True, high_open=True)
        at_least(self, "beta", 0)
        positive_finite(self, "max_weight")


@dataclass
class IQLConfig(TrainConfig):
    algorithm: ClassVar[str] = "iql"  # what its run folders hold (run.json)
    # the floats a sweep may vary (offrl/sweep.py): none is in a shape or in Python control flow
    sweepable: ClassVar[tuple[str, ...]] = tuple(f"iql.{name}" for name in (
        "actor_lr", "critic_lr", "value_lr", "gamma", "tau", "iql_tau", "beta", "max_weight"))
    normalize_states: bool = True  # CORL's IQL normalises states (normalize: true in every Gym config)
    iql: IQLParams = field(default_factory=IQLParams)


# networks
class IQLActor(nn.Module):
    """CORL's GaussianPolicy: mean tanh(MLP(s)) and a learnable state-independent log std clipped to [-20, 2].
    With `deterministic` there is no log std (CORL's DeterministicPolicy); either way it returns (mean, log_std)."""

    action_dim: int
    hidden_dims: tuple[int, ...] = (256, 256)
    deterministic: bool = False

    @nn.compact
    def __call__(self, obs):
        mean = jnp.tanh(MLP(self.hidden_dims, self.action_dim, torch_init=True)(obs))
        if self.deterministic:
            return mean, None
        log_std = self.param("log_std", nn.initializers.zeros, (self.action_dim,))
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class ValueNetwork(nn.Module):
    hidden_dims: tuple[int, ...] = (256, 256)

    @nn.compact
    def __call__(self, obs):
        return MLP(self.hidden_dims, 1, torch_init=True)(obs).squeeze(-1)


# losses that need no network
def expectile_loss(diff: jax.Array, expectile: float) -> jax.Array:
    """E[|tau - 1(u < 0)| u^2]: under-estimates (u > 0) weigh tau, over-estimates 1 - tau."""
    weight = jnp.where(diff < 0, 1.0 - expectile, expectile)
    return jnp.mean(weight * diff**2)


def advantage_weights(advantage: jax.Array, beta: float, max_weight: float) -> jax.Array:
    """min(exp(beta A), max_weight), held constant in the actor's gradient."""
    return jax.lax.stop_gradient(jnp.minimum(jnp.exp(beta * advantage), max_weight))


def gaussian_log_prob(x: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """log N(x; mean, exp(log_std)^2) summed over the last axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * jnp.log(2 * jnp.pi), axis=-1)


def reward_scale(episode_returns: np.ndarray, max_episode_steps: int = MAX_EPISODE_STEPS) -> float:
    """CORL's locomotion reward scale, max_episode_steps / (max return - min return)."""
    returns = np.asarray(episode_returns, np.float64)
    spread = returns.max() - returns.min() if returns.size else 0.0
    if not np.isfinite(spread) or spread <= 0:
        raise DatasetError(f"cannot scale rewards: the dataset's {returns.size} episode returns span {spread}; "
                         "pass --iql.normalize_reward false")
    return float(max_episode_steps / spread)


class IQLState(NamedTuple):
    """The actor's and V's Learner target copies are never updated or read; only Q has a target."""

    actor: Learner
    critic: Learner
    value: Learner
    key: jax.Array


class IQL(NamedTuple):
    """IQL's networks, optimisers and hyperparameters: the pure update functions close over it."""

    actor: IQLActor
    critic: CriticEnsemble
    value: ValueNetwork
    actor_opt: optax.GradientTransformation
    critic_opt: optax.GradientTransformation
    value_opt: optax.GradientTransformation
    actor_schedule: optax.Schedule  # actor learning rate at the actor optimiser's update count
    p: IQLParams

    @classmethod
    def create(cls, p: IQLParams, action_dim: int, total_updates: int) -> "IQL":
        hidden = (p.hidden_dim,) * p.num_layers
        schedule = optax.cosine_decay_schedule(p.actor_lr, total_updates)
        return cls(IQLActor(action_dim, hidden, p.iql_deterministic),
                   CriticEnsemble(p.num_critics, hidden, layer_norm=False, torch_init=True), ValueNetwork(hidden),
                   optax.adam(schedule), optax.adam(p.critic_lr), optax.adam(p.value_lr), schedule, p)

    def init(self, key: jax.Array, obs_dim: int, action_dim: int) -> IQLState:
        key, actor_key, critic_key, value_key = jax.random.split(key, 4)
        obs, action = jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim))
        return IQLState(Learner.create(self.actor.init(actor_key, obs), self.actor_opt),
                        Learner.create(self.critic.init(critic_key, obs, action), self.critic_opt),
                        Learner.create(self.value.init(value_key, obs), self.value_opt), key)

    # losses
    def value_loss(self, value_params, batch: Transitions, target_q: jax.Array):
        """Expectile regression of V(s) on min_i Q'_i(s, a); the advantage Q' - V comes back for the actor."""
        v = self.value.apply(value_params, batch.observations)
        advantage = target_q - v
        loss = expectile_loss(advantage, self.p.iql_tau)
        return loss, (advantage, {"value_loss": loss, "v_mean": v.mean()})

    def critic_loss(self, critic_params, batch: Transitions, next_v: jax.Array):
        """Mean over critics of the MSE to r + gamma (1 - done) V(s')."""
        target = batch.rewards + self.p.gamma * (1.0 - batch.dones) * next_v
        q = self.critic.apply(critic_params, batch.observations, batch.actions)  # [num_critics, B]
        loss = ((q - target[None]) ** 2).mean()
        return loss, {"q_loss": loss, "q_mean": q.mean()}

    def actor_loss(self, actor_params, batch: Transitions, weights: jax.Array):
        """E[w (-log pi(a | s))] for the Gaussian actor, E[w ||pi(s) - a||^2] for the deterministic one."""
        mean, log_std = self.actor.apply(actor_params, batch.observations)
        if self.p.iql_deterministic:
            bc = jnp.sum((mean - batch.actions) ** 2, axis=-1)
        else:
            bc = -gaussian_log_prob(batch.actions, mean, log_std)
        loss = jnp.mean(weights * bc)
        return loss, {"actor_loss": loss, "bc_loss": bc.mean()}

    # one update
    def update(self, state: IQLState, batch: Transitions):
        """V, then Q, then the actor, each on the step's starting networks (as CORL), then the Q target."""
        p = self.p
        target_q = self.critic.apply(state.critic.target_params, batch.observations, batch.actions).min(0)
        next_v = self.value.apply(state.value.params, batch.next_observations)
        grads, (advantage, value_info) = jax.grad(self.value_loss, has_aux=True)(state.value.params, batch,
                                                                                 target_q)
        value = state.value.apply_gradients(grads, self.value_opt)
        grads, critic_info = jax.grad(self.critic_loss, has_aux=True)(state.critic.params, batch, next_v)
        critic = state.critic.apply_gradients(grads, self.critic_opt)
        weights = advantage_weights(advantage, p.beta, p.max_weight)
        actor_lr = self.actor_schedule(state.actor.opt_state[1].count)  # the rate this step uses
        grads, actor_info = jax.grad(self.actor_loss, has_aux=True)(state.actor.params, batch, weights)
        actor = state.actor.apply_gradients(grads, self.actor_opt)
        info = {**value_info, **critic_info, **actor_info, "advantage_mean": advantage.mean(),
                "weight_mean": weights.mean(), "weight_clipped": (weights >= p.max_weight).mean(),
                "actor_lr": actor_lr}
        return state._replace(actor=actor, critic=critic.update_target(p.tau), value=value), info


def make_epoch(iql: IQL, updates_per_epoch: int, unroll: int = 1):
    """One seed's epoch: `updates_per_epoch` updates in one scan, each on a fresh uniform batch."""
    return uniform_epoch(iql.update, (iql.p.batch_size,), updates_per_epoch, unroll)


def policy_params(state: IQLState):
    """The mean network alone: evaluated by the deterministic IQLActor and exported as a project actor."""
    return {"params": {"MLP_0": state.actor.params["params"]["MLP_0"]}}


def make_algorithm(config: IQLConfig, obs_dim: int, action_dim: int) -> Algorithm:
    iql = IQL.create(config.iql, action_dim, config.num_epochs * config.updates_per_epoch)
    mean_actor = IQLActor(action_dim, (config.iql.hidden_dim,) * config.iql.num_layers, deterministic=True)
    return Algorithm(
        name="iql",
        init=lambda key: iql.init(key, obs_dim, action_dim),
        epoch=make_epoch(iql, config.updates_per_epoch, config.scan_unroll),
        policy_params=policy_params,
        act=lambda params, obs: mean_actor.apply(params, obs)[0],
    )


def main(argv=None) -> dict:
    config = load_config(IQLConfig, "iql", argv)
    dataset, normalizer, data = load_training_data(config)
    scale = reward_scale(dataset.episode_returns) if config.iql.normalize_reward else 1.0
    data = data._replace(rewards=data.rewards * scale)
    make = lambda c: make_algorithm(c, dataset.spec.obs_dim, dataset.spec.action_dim)
    return train(config, make(config), dataset, normalizer, data, extra_outputs={"reward_scale": scale},
                 sweep=float_sweep(config, make) if config.sweep else None)


if __name__ == "__main__":
    run_main(main)
