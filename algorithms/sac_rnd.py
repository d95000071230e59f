"""SAC-RND: Anti-Exploration by Random Network Distillation (Nikulin et al., ICML 2023), in JAX with vmapped seeds.

    python algorithms/sac_rnd.py --config configs/hopper_medium.yaml [--num_seeds 5] [--sac_rnd.actor_beta 25]

SAC whose actor loss and critic target are penalised by an RND bonus b(s, a) = ||f(s, a) - g(s, a)||^2 / std_D,
std_D the running std of that error on the data. RND trains for `rnd_pretrain_epochs` warm-up epochs, then is
frozen with its error statistics. Defaults follow the authors' JAX code (tinkoff-ai/sac-rnd) and CORL's port
(branch howuhh/sac-rnd, algorithms/sac_rnd_jax.py), which agree; the per-dataset betas are CORL's, in
configs/<env>_<dataset>.yaml. `num_epochs` counts the RND epochs too (3001 = 1 + 3000). Only the predictor has an
optimiser: the official code's Adam on the prior never moves it, the prior's gradient being zero.
"""

from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from offrl.cli import run_main
from offrl.config import FieldError
from offrl.datasets import Transitions
from offrl.networks import CriticEnsemble, Learner, pytorch_uniform, uniform
from offrl.replay import uniform_epoch
from offrl.run_dir import load_config
from offrl.train_config import TrainConfig, at_least, check_td_learning, positive_finite
from offrl.training import Algorithm, load_training_data, train


@dataclass
class SACRNDParams:
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    alpha_lr: float = 1e-3
    rnd_lr: float = 3e-4
    hidden_dim: int = 256
    num_layers: int = 3  # hidden layers of actor and critics
    num_critics: int = 2
    critic_layer_norm: bool = True
    batch_size: int = 1024
    gamma: float = 0.99
    tau: float = 5e-3  # Polyak rate of the critic target
    actor_beta: float = 1.0  # beta_actor: weight of b(s, pi(s)) in the actor loss
    critic_beta: float = 1.0  # beta_critic: weight of b(s', a') in the critic target
    init_alpha: float = 1.0  # initial temperature
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    rnd_hidden_dim: int = 256
    rnd_embedding_dim: int = 32
    rnd_num_layers: int = 3  # hidden layers of predictor (the bilinear one included) and prior
    rnd_pretrain_epochs: int = 1  # RND epochs before SAC; RND is frozen after
    rnd_switch_features: bool = True  # action as the feature stream, state as the FiLM / bilinear context

    def validate(self) -> None:
        check_td_learning(self, ("actor_lr", "critic_lr", "alpha_lr", "rnd_lr"))
        for name in ("num_critics", "rnd_hidden_dim", "rnd_embedding_dim", "rnd_num_layers"):
            at_least(self, name, 1)
        for name in ("actor_beta", "critic_beta"):
            at_least(self, name, 0)
        positive_finite(self, "init_alpha")
        if not self.log_std_min < self.log_std_max:
            raise FieldError("log_std_min", f"must be below log_std_max ({self.log_std_max}), got {self.log_std_min}")
        at_least(self, "rnd_pretrain_epochs", 1)  # the bonus divides by the error std measured in pretraining


@dataclass
class SACRNDConfig(TrainConfig):
    algorithm: ClassVar[str] = "sac_rnd"  # what its run folders hold (run.json)
    num_epochs: int = 3001  # rnd_pretrain_epochs RND epochs + 3000 SAC epochs
    normalize_states: bool = False  # raw states, as the official actor and critics (RND normalises its own)
    sac_rnd: SACRNDParams = field(default_factory=SACRNDParams)

    def validate(self) -> None:
        super().validate()
        if self.num_epochs <= self.sac_rnd.rnd_pretrain_epochs:
            raise FieldError("num_epochs", f"counts the RND pretraining epochs (sac_rnd.rnd_pretrain_epochs = "
                                           f"{self.sac_rnd.rnd_pretrain_epochs}) and must be larger to train SAC at "
                                           f"all, got {self.num_epochs}")


def fan_in_uniform(fan_in: int):
    """PyTorch's nn.Linear / nn.Bilinear default: uniform in +-1/sqrt(fan_in), for kernels and biases alike."""
    return uniform(1.0 / np.sqrt(fan_in))


def rnd_dense(features: int, fan_in: int) -> nn.Dense:
    return nn.Dense(features, kernel_init=fan_in_uniform(fan_in), bias_init=fan_in_uniform(fan_in))


class MeanMLP(nn.Module):
    """The actor's trunk and mean head, in `offrl.networks.export_actor`'s layout: tanh(mean) is the policy."""

    action_dim: int
    hidden_dims: tuple[int, ...]

    @nn.compact
    def __call__(self, obs):
        x = obs
        for width in self.hidden_dims:
            x = nn.relu(nn.Dense(width, kernel_init=pytorch_uniform, bias_init=nn.initializers.constant(0.1))(x))
        head = uniform(1e-3)
        return x, nn.Dense(self.action_dim, kernel_init=head, bias_init=head)(x)


class TanhGaussianActor(nn.Module):
    """obs -> (mean, log_std) of the Gaussian that tanh squashes; log_std clipped to [log_std_min, log_std_max]."""

    action_dim: int
    hidden_dims: tuple[int, ...] = (256, 256, 256)
    log_std_min: float = -5.0
    log_std_max: float = 2.0

    @nn.compact
    def __call__(self, obs):
        trunk, mean = MeanMLP(self.action_dim, tuple(self.hidden_dims), name="MLP_0")(obs)
        head = uniform(1e-3)
        log_std = nn.Dense(self.action_dim, kernel_init=head, bias_init=head, name="log_std")(trunk)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


def sample_tanh_gaussian(mean, log_std, key):
    """a = tanh(mean + std * eps), eps ~ N(0, 1) of mean's shape from `key`, and log pi(a) summed over dims."""
    eps = jax.random.normal(key, mean.shape)
    u = mean + jnp.exp(log_std) * eps
    log_normal = -0.5 * eps**2 - log_std - 0.5 * np.log(2 * np.pi)
    log_det = 2.0 * (np.log(2.0) - u - jax.nn.softplus(-2.0 * u))  # log(1 - tanh(u)^2), stable
    return jnp.tanh(u), jnp.sum(log_normal - log_det, axis=-1)


class BilinearDense(nn.Module):
    """out_k = x^T W_k z + b_k, PyTorch's nn.Bilinear (init +-1/sqrt(dim x))."""

    features: int

    @nn.compact
    def __call__(self, x, z):
        init = fan_in_uniform(x.shape[-1])
        kernel = self.param("kernel", init, (self.features, x.shape[-1], z.shape[-1]))
        bias = self.param("bias", init, (self.features,))
        return jnp.einsum("...i,kij,...j->...k", x, kernel, z) + bias


class RNDPredictor(nn.Module):
    """f(feature, context): a bilinear first layer, then ReLU layers and a linear embedding."""

    hidden_dim: int = 256
    embedding_dim: int = 32
    num_layers: int = 3

    @nn.compact
    def __call__(self, feature, context):
        x = nn.relu(BilinearDense(self.hidden_dim)(feature, context))
        for _ in range(self.num_layers - 1):
            x = nn.relu(rnd_dense(self.hidden_dim, self.hidden_dim)(x))
        return rnd_dense(self.embedding_dim, self.hidden_dim)(x)


class RNDPrior(nn.Module):
    """g(feature, context): an MLP on the feature whose last hidden layer is FiLM-modulated by the context."""

    hidden_dim: int = 256
    embedding_dim: int = 32
    num_layers: int = 3

    @nn.compact
    def __call__(self, feature, context):
        film = rnd_dense(2 * self.hidden_dim, context.shape[-1])(context)
        scale, shift = jnp.split(film, 2, axis=-1)
        x = feature
        for i in range(self.num_layers):
            x = rnd_dense(self.hidden_dim, x.shape[-1])(x)
            if i == self.num_layers - 1:
                x = scale * x + shift
            x = nn.relu(x)
        return rnd_dense(self.embedding_dim, self.hidden_dim)(x)


class InputMoments(NamedTuple):
    """The dataset's state and action mean and std, which RND normalises its inputs by (official: std + 1e-8)."""

    state_mean: jax.Array
    state_std: jax.Array
    action_mean: jax.Array
    action_std: jax.Array

    @classmethod
    def fit(cls, observations, actions) -> "InputMoments":
        observations, actions = jnp.asarray(observations), jnp.asarray(actions)
        return cls(observations.mean(0), observations.std(0), actions.mean(0), actions.std(0))

    def normalize(self, obs, actions):
        return ((obs - self.state_mean) / (self.state_std + 1e-8),
                (actions - self.action_mean) / (self.action_std + 1e-8))


class RunningMoments(NamedTuple):
    """Running mean and variance of a scalar stream, merged batch by batch (Chan et al.'s parallel update)."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @classmethod
    def create(cls, eps: float = 1e-4) -> "RunningMoments":
        return cls(jnp.zeros(()), jnp.zeros(()), jnp.full((), eps))

    def update(self, x: jax.Array) -> "RunningMoments":
        n = x.shape[0]
        delta = x.mean() - self.mean
        total = self.count + n
        m2 = self.var * self.count + x.var() * n + delta**2 * self.count * n / total
        return RunningMoments(self.mean + delta * n / total, m2 / total, total)

    @property
    def std(self) -> jax.Array:
        return jnp.sqrt(self.var)


class RNDState(NamedTuple):
    predictor: Learner  # no target
    prior_params: Any  # g: random and never trained
    error_moments: RunningMoments  # of ||f - g||^2 on dataset batches during pretraining


class SACRNDState(NamedTuple):
    actor: Learner  # no target
    critic: Learner  # with its Polyak target
    log_alpha: Learner  # no target
    rnd: RNDState
    key: jax.Array


class SACRND(NamedTuple):
    """SAC-RND's networks, optimisers, RND input moments and hyperparameters: the pure updates close over it."""

    actor: TanhGaussianActor
    critic: CriticEnsemble
    predictor: RNDPredictor
    prior: RNDPrior
    actor_opt: optax.GradientTransformation
    critic_opt: optax.GradientTransformation
    alpha_opt: optax.GradientTransformation
    rnd_opt: optax.GradientTransformation
    moments: InputMoments
    target_entropy: float
    p: SACRNDParams

    @classmethod
    def create(cls, p: SACRNDParams, action_dim: int, moments: InputMoments) -> "SACRND":
        hidden = (p.hidden_dim,) * p.num_layers
        return cls(TanhGaussianActor(action_dim, hidden, p.log_std_min, p.log_std_max),
                   CriticEnsemble(p.num_critics, hidden, p.critic_layer_norm),
                   RNDPredictor(p.rnd_hidden_dim, p.rnd_embedding_dim, p.rnd_num_layers),
                   RNDPrior(p.rnd_hidden_dim, p.rnd_embedding_dim, p.rnd_num_layers),
                   optax.adam(p.actor_lr), optax.adam(p.critic_lr), optax.adam(p.alpha_lr), optax.adam(p.rnd_lr),
                   moments, -float(action_dim), p)

    def init(self, key: jax.Array, obs_dim: int, action_dim: int) -> SACRNDState:
        key, actor_key, critic_key, predictor_key, prior_key = jax.random.split(key, 5)
        obs, action = jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim))
        feature, context = self.rnd_streams(obs, action)
        predictor = self.predictor.init(predictor_key, feature, context)
        rnd = RNDState(Learner.create(predictor, self.rnd_opt, target=False),
                       self.prior.init(prior_key, feature, context), RunningMoments.create())
        log_alpha = jnp.full((), np.log(self.p.init_alpha), jnp.float32)
        return SACRNDState(Learner.create(self.actor.init(actor_key, obs), self.actor_opt, target=False),
                           Learner.create(self.critic.init(critic_key, obs, action), self.critic_opt),
                           Learner.create(log_alpha, self.alpha_opt, target=False), rnd, key)

    def act(self, actor_params, obs: jax.Array) -> jax.Array:
        """The deterministic policy used for evaluation: tanh(mean)."""
        return jnp.tanh(self.actor.apply(actor_params, obs)[0])

    def sample_actions(self, actor_params, obs, key):
        return sample_tanh_gaussian(*self.actor.apply(actor_params, obs), key)

    def rnd_streams(self, obs, actions):
        """Normalised (feature, context) for the RND networks: (action, state) when switch_features."""
        obs, actions = self.moments.normalize(obs, actions)
        return (actions, obs) if self.p.rnd_switch_features else (obs, actions)

    def rnd_error(self, predictor_params, prior_params, obs, actions) -> jax.Array:
        """||f(s, a) - g(s, a)||^2 per sample, [B]; the prior is not differentiated."""
        feature, context = self.rnd_streams(obs, actions)
        prediction = self.predictor.apply(predictor_params, feature, context)
        prior = jax.lax.stop_gradient(self.prior.apply(prior_params, feature, context))
        return jnp.sum((prediction - prior) ** 2, axis=-1)

    def rnd_bonus(self, rnd: RNDState, obs, actions) -> jax.Array:
        """b(s, a): the RND error divided by the std of the error on the data."""
        return self.rnd_error(rnd.predictor.params, rnd.prior_params, obs, actions) / rnd.error_moments.std

    def rnd_loss(self, predictor_params, prior_params, batch: Transitions):
        errors = self.rnd_error(predictor_params, prior_params, batch.observations, batch.actions)
        return errors.mean(), errors

    def update_rnd(self, state: SACRNDState, batch: Transitions):
        """One predictor step; the batch's errors (before the step) join the moments, metrics use the std after it
        (the one before is 0 on the first step)."""
        key, random_key = jax.random.split(state.key)
        rnd = state.rnd
        (loss, errors), grads = jax.value_and_grad(self.rnd_loss, has_aux=True)(rnd.predictor.params,
                                                                                rnd.prior_params, batch)
        rnd = RNDState(rnd.predictor.apply_gradients(grads, self.rnd_opt), rnd.prior_params,
                       rnd.error_moments.update(errors))
        random_actions = jax.random.uniform(random_key, batch.actions.shape, minval=-1.0, maxval=1.0)
        std = rnd.error_moments.std
        info = {"rnd_loss": loss, "rnd_std": std, "rnd_data": loss / std,
                "rnd_random": self.rnd_bonus(rnd, batch.observations, random_actions).mean()}
        return state._replace(rnd=rnd, key=key), info

    def actor_loss(self, actor_params, state: SACRNDState, batch: Transitions, key: jax.Array):
        """mean(alpha log pi(a|s) + beta_actor b(s, a) - min_i Q_i(s, a)), a ~ pi(s) reparameterised."""
        actions, log_prob = self.sample_actions(actor_params, batch.observations, key)
        bonus = self.rnd_bonus(state.rnd, batch.observations, actions)
        q = self.critic.apply(state.critic.params, batch.observations, actions).min(0)
        alpha = jnp.exp(state.log_alpha.params)
        loss = jnp.mean(alpha * log_prob + self.p.actor_beta * bonus - q)
        return loss, {"actor_loss": loss, "entropy": -log_prob.mean(), "rnd_policy": bonus.mean(),
                      "action_mse": jnp.mean((actions - batch.actions) ** 2)}

    def alpha_loss(self, log_alpha, entropy):
        """alpha (H - H_target): alpha grows while the batch entropy is below the target."""
        return jnp.exp(log_alpha) * (entropy - self.target_entropy)

    def critic_target(self, state: SACRNDState, batch: Transitions, key: jax.Array) -> jax.Array:
        """r + gamma (1 - done) (min_i Q'_i(s', a') - alpha log pi(a'|s') - beta_critic b(s', a')), a' ~ pi(s')."""
        next_actions, next_log_prob = self.sample_actions(state.actor.params, batch.next_observations, key)
        bonus = self.rnd_bonus(state.rnd, batch.next_observations, next_actions)
        next_q = self.critic.apply(state.critic.target_params, batch.next_observations, next_actions).min(0)
        next_v = next_q - jnp.exp(state.log_alpha.params) * next_log_prob - self.p.critic_beta * bonus
        return batch.rewards + (1.0 - batch.dones) * self.p.gamma * next_v

    def critic_loss(self, critic_params, batch: Transitions, target: jax.Array):
        q = self.critic.apply(critic_params, batch.observations, batch.actions)  # [num_critics, B]
        loss = ((q - target[None]) ** 2).mean(1).sum(0)
        return loss, {"critic_loss": loss, "q_min": q.min(0).mean()}

    def update(self, state: SACRNDState, batch: Transitions):
        """Actor, then alpha on the actor step's entropy, then the critic (a' from the new actor, the old alpha)
        and its Polyak target. RND is only read."""
        key, actor_key, critic_key, random_key = jax.random.split(state.key, 4)
        grads, info = jax.grad(self.actor_loss, has_aux=True)(state.actor.params, state, batch, actor_key)
        actor = state.actor.apply_gradients(grads, self.actor_opt)
        alpha_loss, alpha_grad = jax.value_and_grad(self.alpha_loss)(state.log_alpha.params, info["entropy"])
        log_alpha = state.log_alpha.apply_gradients(alpha_grad, self.alpha_opt)
        target = self.critic_target(state._replace(actor=actor), batch, critic_key)
        critic_grads, critic_info = jax.grad(self.critic_loss, has_aux=True)(state.critic.params, batch, target)
        critic = state.critic.apply_gradients(critic_grads, self.critic_opt).update_target(self.p.tau)
        random_actions = jax.random.uniform(random_key, batch.actions.shape, minval=-1.0, maxval=1.0)
        info = {**info, **critic_info, "alpha": jnp.exp(state.log_alpha.params), "alpha_loss": alpha_loss,
                "rnd_random": self.rnd_bonus(state.rnd, batch.observations, random_actions).mean()}
        return SACRNDState(actor, critic, log_alpha, state.rnd, key), info


def make_epochs(sr: SACRND, updates_per_epoch: int, unroll: int = 1):
    """One seed's RND pretraining epoch and SAC epoch, each a scan of updates on fresh uniform batches."""
    return tuple(uniform_epoch(update, (sr.p.batch_size,), updates_per_epoch, unroll)
                 for update in (sr.update_rnd, sr.update))


def make_algorithm(config: SACRNDConfig, obs_dim: int, action_dim: int, moments: InputMoments) -> Algorithm:
    p = config.sac_rnd
    if p.rnd_pretrain_epochs < 1:
        raise ValueError("sac_rnd.rnd_pretrain_epochs must be at least 1: the bonus divides by the std of the RND "
                         "error measured during pretraining")
    if config.num_epochs <= p.rnd_pretrain_epochs:
        raise ValueError(f"num_epochs ({config.num_epochs}) counts the RND pretraining epochs "
                         f"({p.rnd_pretrain_epochs}); it must be larger to train SAC at all")
    sr = SACRND.create(p, action_dim, moments)
    rnd_epoch, sac_epoch = make_epochs(sr, config.updates_per_epoch, config.scan_unroll)
    return Algorithm(
        name="sac_rnd",
        init=lambda key: sr.init(key, obs_dim, action_dim),
        epoch=sac_epoch,
        policy_params=lambda state: state.actor.params,
        act=sr.act,
        warmup_epoch=rnd_epoch,
        warmup_epochs=p.rnd_pretrain_epochs,
    )


def main(argv=None) -> dict:
    config = load_config(SACRNDConfig, "sac_rnd", argv)
    dataset, normalizer, data = load_training_data(config)
    moments = InputMoments.fit(data.observations, data.actions)
    algorithm = make_algorithm(config, dataset.spec.obs_dim, dataset.spec.action_dim, moments)
    return train(config, algorithm, dataset, normalizer, data)


if __name__ == "__main__":
    run_main(main)
