"""ReBRAC: Revisited Behavior-Regularized Actor-Critic (Tarasov et al., 2023), in JAX with vmapped seeds.

    python algorithms/rebrac.py --config configs/walker2d_medium.yaml [--num_seeds 5] [--rebrac.actor_bc_coef 0.1]

Defaults are CORL's JAX ReBRAC (algorithms/offline/rebrac.py) and its Gym configs, raw states included; the
per-dataset betas are in configs/<env>_<dataset>.yaml (tests/test_corl_settings.py checks them).
"""


from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import optax

from offrl import corl
from offrl.cli import run_main
from offrl.config import FieldError
from offrl.datasets import Transitions
from offrl.networks import CriticEnsemble, DeterministicActor, Learner
from offrl.replay import uniform_epoch
from offrl.run_dir import load_config
from offrl.sweep import float_sweep
from offrl.train_config import TrainConfig, at_least, check_td_learning
from offrl.training import Algorithm, load_training_data, train


@dataclass
class ReBRACParams:
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    hidden_dim: int = 256
    num_layers: int = 3  # hidden layers of actor and critics
    actor_layer_norm: bool = False
    critic_layer_norm: bool = True
    num_critics: int = 2
    batch_size: int = 1024
    gamma: float = 0.99
    tau: float = 5e-3  # Polyak rate of both targets
    policy_noise: float = 0.2  # std of the target policy smoothing noise
    noise_clip: float = 0.5
    policy_freq: int = 2  # critic updates per actor (and target) update
    actor_bc_coef: float = 1e-3  # beta1
    critic_bc_coef: float = 1e-3  # beta2
    normalize_q: bool = True  # lambda = 1 / mean|Q| in the actor loss

    def validate(self) -> None:
        check_td_learning(self, ("actor_lr", "critic_lr"))
        at_least(self, "num_critics", 1)
        at_least(self, "policy_freq", 1)
        for name in ("policy_noise", "noise_clip", "actor_bc_coef", "critic_bc_coef"):
            at_least(self, name, 0)
        if self.actor_layer_norm:
            raise FieldError("actor_layer_norm", "must be false: the exported actors (actor_seed<k>.npz, "
                                                 "offrl.networks.export_actor) have no LayerNorm")


# CORL's algorithms/offline/rebrac.py `Config`: each key and the field it sets (docs/corl_compat.md)
ONE_DEPTH = "ReBRAC here has one depth for the actor and the critics"
REBRAC_CORL_KEYS = {
    **corl.WANDB,
    "actor_learning_rate": corl.field("rebrac.actor_lr"),
    "critic_learning_rate": corl.field("rebrac.critic_lr"),
    "hidden_dim": corl.field("rebrac.hidden_dim"),
    "actor_n_hiddens": corl.field("rebrac.num_layers", shared=ONE_DEPTH),
    "critic_n_hiddens": corl.field("rebrac.num_layers", shared=ONE_DEPTH),
    "gamma": corl.field("rebrac.gamma"),
    "tau": corl.field("rebrac.tau"),
    "actor_bc_coef": corl.field("rebrac.actor_bc_coef"),
    "critic_bc_coef": corl.field("rebrac.critic_bc_coef"),
    "actor_ln": corl.field("rebrac.actor_layer_norm"),
    "critic_ln": corl.field("rebrac.critic_layer_norm"),
    "policy_noise": corl.field("rebrac.policy_noise"),
    "noise_clip": corl.field("rebrac.noise_clip"),
    "policy_freq": corl.field("rebrac.policy_freq"),
    "normalize_q": corl.field("rebrac.normalize_q"),
    "dataset_name": corl.field("dataset"),
    "batch_size": corl.field("rebrac.batch_size"),
    "num_epochs": corl.field("num_epochs"),
    "num_updates_on_epoch": corl.field("updates_per_epoch"),
    "normalize_reward": corl.raw_rewards("ReBRAC"),
    "normalize_states": corl.field("normalize_states"),
    "eval_episodes": corl.field("eval_episodes"),
    "eval_every": corl.field("eval_every"),
    "train_seed": corl.field("seed"),
    "eval_seed": corl.field("eval_seed"),
}
# Fields of the rebrac section that were removed (TrainConfig.retired_fields); MoReBRAC's section is the same.
REBRAC_RETIRED = {
    "rebrac.fused_critic": "the fused Pallas critic layers were removed, being slower than XLA's kernels on an H200 "
                           "at 1, 10 and 100 seeds (docs/benchmarks.md); they changed kernels, not what is trained",
}
REBRAC_SWEEPABLE = tuple(f"rebrac.{name}" for name in ("actor_lr", "critic_lr", "gamma", "tau", "policy_noise",
                                                         "noise_clip", "actor_bc_coef", "critic_bc_coef"))


@dataclass
class ReBRACConfig(TrainConfig):
    algorithm: ClassVar[str] = "rebrac"  # what its run folders hold (run.json)
    sweepable: ClassVar[tuple[str, ...]] = REBRAC_SWEEPABLE
    retired_fields: ClassVar[dict[str, str]] = REBRAC_RETIRED
    corl_keys: ClassVar[dict] = REBRAC_CORL_KEYS
    normalize_states: bool = False  # raw states, as CORL's ReBRAC
    rebrac: ReBRACParams = field(default_factory=ReBRACParams)

    def validate(self) -> None:
        super().validate()
        check_multiple(self, "rebrac")


class ReBRACState(NamedTuple):
    actor: Learner
    critic: Learner
    key: jax.Array


class ActorCritic(NamedTuple):
    """ReBRAC's networks, optimisers and hyperparameters: the pure update functions close over it."""

    actor: DeterministicActor
    critic: CriticEnsemble
    actor_opt: optax.GradientTransformation
    critic_opt: optax.GradientTransformation
    p: ReBRACParams

    section = "rebrac"  # the config section of `p`, for error messages
    actor_after_last_critic = False  # where the actor steps in a group of policy_freq updates: see update_group

    @classmethod
    def create(cls, p: ReBRACParams, action_dim: int) -> "ActorCritic":
        hidden = (p.hidden_dim,) * p.num_layers
        return cls(DeterministicActor(action_dim, hidden, p.actor_layer_norm),
                   CriticEnsemble(p.num_critics, hidden, p.critic_layer_norm),
                   optax.adam(p.actor_lr), optax.adam(p.critic_lr), p)

    def init(self, key: jax.Array, obs_dim: int, action_dim: int) -> ReBRACState:
        key, actor_key, critic_key = jax.random.split(key, 3)
        obs, action = jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim))
        actor = Learner.create(self.actor.init(actor_key, obs), self.actor_opt)
        critic = Learner.create(self.critic.init(critic_key, obs, action), self.critic_opt)
        return ReBRACState(actor, critic, key)

    def target_actions(self, state: ReBRACState, next_observations: jax.Array, key: jax.Array) -> jax.Array:
        """a' = pi'(s') + clipped Gaussian noise, clipped to the action box (TD3's target policy smoothing)."""
        p = self.p
        next_actions = self.actor.apply(state.actor.target_params, next_observations)
        noise = jnp.clip(p.policy_noise * jax.random.normal(key, next_actions.shape), -p.noise_clip, p.noise_clip)
        return jnp.clip(next_actions + noise, -1.0, 1.0)

    def critic_target(self, state: ReBRACState, batch: Transitions, key: jax.Array) -> jax.Array:
        """r + gamma (1 - done) (min_i Q'_i(s', a') - beta2 ||a' - a'_data||^2), a' from `target_actions`."""
        p = self.p
        next_actions = self.target_actions(state, batch.next_observations, key)
        bc_penalty = jnp.sum((next_actions - batch.next_actions) ** 2, axis=-1)
        next_q = self.critic.apply(state.critic.target_params, batch.next_observations, next_actions).min(0)
        return batch.rewards + (1.0 - batch.dones) * p.gamma * (next_q - p.critic_bc_coef * bc_penalty)

    def critic_loss(self, critic_params, batch: Transitions, target: jax.Array):
        q = self.critic.apply(critic_params, batch.observations, batch.actions)  # [num_critics, B]
        loss = ((q - target[None]) ** 2).mean(1).sum(0)
        return loss, {"critic_loss": loss, "q_mean": q.mean()}

    def actor_loss(self, actor_params, critic_params, batch: Transitions):
        """mean(beta1 ||pi(s) - a||^2 - lambda min_i Q_i(s, pi(s))), lambda = sg(1 / mean|Q|)."""
        p = self.p
        actions = self.actor.apply(actor_params, batch.observations)
        bc_penalty = jnp.sum((actions - batch.actions) ** 2, axis=-1)
        q = self.critic.apply(critic_params, batch.observations, actions).min(0)
        lmbda = jax.lax.stop_gradient(1.0 / jnp.abs(q).mean()) if p.normalize_q else 1.0
        loss = jnp.mean(p.actor_bc_coef * bc_penalty - lmbda * q)
        return loss, {"actor_loss": loss, "bc_mse": bc_penalty.mean(), "lambda": lmbda}

    def update_critic(self, state: ReBRACState, batch: Transitions, key: jax.Array):
        target = self.critic_target(state, batch, key)
        grads, info = jax.grad(self.critic_loss, has_aux=True)(state.critic.params, batch, target)
        return state._replace(critic=state.critic.apply_gradients(grads, self.critic_opt)), info

    def update_actor(self, state: ReBRACState, batch: Transitions):
        """Actor step on the current critic, then both Polyak targets."""
        grads, info = jax.grad(self.actor_loss, has_aux=True)(state.actor.params, state.critic.params, batch)
        actor = state.actor.apply_gradients(grads, self.actor_opt).update_target(self.p.tau)
        return state._replace(actor=actor, critic=state.critic.update_target(self.p.tau)), info

    def update_group(self, state: ReBRACState, batches: Transitions):
        """policy_freq critic updates on `batches` [policy_freq, B], the actor and targets after the first (or last)."""
        key, *noise_keys = jax.random.split(state.key, self.p.policy_freq + 1)
        state = state._replace(key=key)
        actor_step = self.p.policy_freq - 1 if self.actor_after_last_critic else 0
        for i in range(self.p.policy_freq):
            batch = jax.tree.map(lambda x, i=i: x[i], batches)
            state, critic_info = self.update_critic(state, batch, noise_keys[i])
            if i == actor_step:
                state, actor_info = self.update_actor(state, batch)
                info = {**critic_info, **actor_info}
        return state, info


def policy_groups(updates_per_epoch: int, policy_freq: int, section: str) -> int:
    """The epoch's number of policy_freq-update groups; a FieldError unless whole."""
    if updates_per_epoch % policy_freq:
        raise FieldError("updates_per_epoch", f"must be a multiple of {section}.policy_freq ({policy_freq}), got "
                                              f"{updates_per_epoch}")
    return updates_per_epoch // policy_freq


def check_multiple(config: TrainConfig, section: str) -> None:
    policy_groups(config.updates_per_epoch, getattr(config, section).policy_freq, section)


def make_epoch(ac: ActorCritic, updates_per_epoch: int, unroll: int = 1):
    """One seed's epoch: a scan over groups of policy_freq updates, each on fresh uniform batches."""
    p = ac.p
    groups = policy_groups(updates_per_epoch, p.policy_freq, ac.section)
    return uniform_epoch(ac.update_group, (p.policy_freq, p.batch_size), groups, unroll)


def offline_algorithm(name: str, ac: ActorCritic, config: TrainConfig, obs_dim: int, action_dim: int) -> Algorithm:
    """The shared loop's view of an actor-critic of this family trained on the offline data alone."""
    return Algorithm(
        name=name,
        init=lambda key: ac.init(key, obs_dim, action_dim),
        epoch=make_epoch(ac, config.updates_per_epoch, config.scan_unroll),
        policy_params=lambda state: state.actor.params,
        act=ac.actor.apply,
    )


def make_algorithm(config: ReBRACConfig, obs_dim: int, action_dim: int) -> Algorithm:
    return offline_algorithm("rebrac", ActorCritic.create(config.rebrac, action_dim), config, obs_dim, action_dim)


def main(argv=None) -> dict:
    config = load_config(ReBRACConfig, "rebrac", argv)
    dataset, normalizer, data = load_training_data(config)
    make = lambda c: make_algorithm(c, dataset.spec.obs_dim, dataset.spec.action_dim)
    return train(config, make(config), dataset, normalizer, data,
                 sweep=float_sweep(config, make) if config.sweep else None)


if __name__ == "__main__":
    run_main(main)
