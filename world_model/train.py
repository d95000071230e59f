"""Stage 1: train the world model (dynamics, then VAE) on an environment's datasets, once, and cache it.

    python -m world_model.train --config configs/hopper_medium.yaml [--world_model.max_epochs 20]

docs/morebrac.md lists the training choices; the cache is keyed by the settings and the data's content.
"""

import time
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import optax

from offrl import stopping
from offrl.cli import run_main
from offrl.config import FieldError
from offrl.datasets import DatasetError
from offrl.envs import EnvSpec, parse_dataset_name
from offrl.run_dir import RunLock, load_config
from offrl.train_config import TrainConfig, at_least, in_range, positive_finite
from world_model.cache import check_writable, data_digest, lookup, save_or_keep, training_lock_name
from world_model.dynamics import DeltaStats, DynamicsSpec, decode, init_dynamics, shift_window, zero_hidden
from world_model.lstm import check_schedule, resolve_schedule
from world_model.model import WorldModel, WorldModelSpec
from world_model.sequences import Trajectories, gather_windows, load_trajectories, make_trajectories
from world_model.vae import vae_loss


@dataclass
class WorldModelConfig:
    datasets: list[str] = field(default_factory=list)  # D4RL names; empty: the run's own dataset
    dataset_paths: list[str] = field(default_factory=list)  # files or Minari folders, read besides `datasets`
    history: int = 10  # n
    lstm_layers: int = 10
    lstm_hidden: int = 128
    gru_hidden: int = 512
    # The order of the LSTM's cells, not part of the model (world_model/lstm.py).
    lstm_schedule: str = "auto"
    refinement: bool = True  # the GRU refinement module; False gives MORE's LSTM-only simulator
    dropout: float = 0.1
    horizon: int = 5  # tau: autoregressive training steps
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-5
    grad_clip: float = 1.0
    max_epochs: int = 40
    steps_per_epoch: int = 500
    patience: int = 4  # epochs without a better validation loss before stopping
    time_limit_minutes: float = 0.0  # stop the dynamics after the epoch that passes this (0: no limit)
    val_fraction: float = 0.1  # of episodes held out
    val_windows: int = 4096
    vae_hidden: int = 750
    vae_latent: int = 0  # 0: 2 x action_dim
    vae_kl_weight: float = 0.5
    vae_steps: int = 20000
    vae_batch_size: int = 256
    vae_lr: float = 1e-3
    seed: int = 0
    cache_dir: str = "~/.cache/morebrac/world_models"

    def __post_init__(self):
        check_schedule(self.lstm_schedule, "world_model.lstm_schedule", allow_auto=True)

    def validate(self) -> None:
        for name in ("history", "lstm_layers", "lstm_hidden", "gru_hidden", "horizon", "batch_size", "max_epochs",
                     "steps_per_epoch", "patience", "val_windows", "vae_hidden", "vae_steps", "vae_batch_size"):
            at_least(self, name, 1)
        for name in ("vae_latent", "weight_decay", "vae_kl_weight"):
            at_least(self, name, 0)
        positive_finite(self, "lr", "vae_lr", "grad_clip")
        in_range(self, "dropout", 0, 1, high_open=True)
        in_range(self, "val_fraction", 0, 1, low_open=True, high_open=True)
        if not (np.isfinite(self.time_limit_minutes) and self.time_limit_minutes >= 0):
            raise FieldError("time_limit_minutes", f"must be 0 (no limit) or more, got {self.time_limit_minutes!r}")


@dataclass
class StageOneConfig(TrainConfig):
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)


def sources(config: TrainConfig, wm: WorldModelConfig) -> list[tuple[str, str]]:
    """(dataset name, dataset path) pairs the world model is trained on."""
    pairs = [(name, "") for name in wm.datasets] + [("", path) for path in wm.dataset_paths]
    return pairs or [(config.dataset, config.dataset_path)]


def split_episodes(start: np.ndarray, val_fraction: float, seed: int) -> np.ndarray:
    """A boolean per row: True where the row's episode is held out for validation."""
    episodes = np.unique(start)
    rng = np.random.default_rng(seed)
    n_val = max(1, round(val_fraction * len(episodes))) if len(episodes) > 1 else 0
    val = set(rng.choice(episodes, n_val, replace=False).tolist())
    return np.isin(start, list(val))


def target_stats(traj: Trajectories, rows: np.ndarray) -> DeltaStats:
    delta = np.asarray(traj.next_states - traj.states)[rows]
    rewards = np.asarray(traj.rewards)[rows]
    return DeltaStats(jnp.asarray(delta.mean(0)), jnp.asarray(delta.std(0) + 1e-6),
                      jnp.asarray(rewards.mean()), jnp.asarray(rewards.std() + 1e-6))


def multistep(spec: WorldModelSpec, params, traj: Trajectories, stats: DeltaStats, t, horizon: int, key=None):
    """(next states, rewards, valid masks, target rows) [H, B, ...] of autoregressive predictions along the real
    actions from rows t; step h is valid while row t + h is in t's episode and has a known successor."""
    model = spec.dynamics_net
    n_rows = traj.rewards.shape[0]
    states, actions, pad = gather_windows(traj, t, spec.dynamics.history)
    end = traj.episode_end[t]

    def step(carry, h):
        states, actions, pad, hidden = carry
        row = jnp.minimum(t + h, n_rows - 1)
        valid = ((t + h) <= end) & (traj.has_next[row] > 0)
        rngs = {} if key is None else {"dropout": jax.random.fold_in(key, h)}
        pred = model.apply(params, states, actions, pad, hidden, deterministic=key is None, rngs=rngs)
        next_state, reward = decode(stats, states[:, -1], pred)
        next_action = traj.actions[jnp.minimum(row + 1, n_rows - 1)]
        states, actions, pad = shift_window(states, actions, pad, next_state, next_action)
        return (states, actions, pad, pred.hidden), (next_state, reward, valid.astype(jnp.float32), row)

    carry = (states, actions, pad, zero_hidden(spec.dynamics, t.shape))
    return jax.lax.scan(step, carry, jnp.arange(horizon))[1]


def dynamics_loss(spec, params, traj, stats, t, horizon, key):
    """Masked MSE of next states (in delta-std units) and rewards, summed over the horizon, per valid window."""
    next_state, reward, valid, row = multistep(spec, params, traj, stats, t, horizon, key)
    state_err = jnp.mean(((next_state - traj.next_states[row]) / stats.delta_std) ** 2, -1)
    reward_err = ((reward - traj.rewards[row]) / stats.reward_std) ** 2
    return jnp.sum(valid * (state_err + reward_err)) / jnp.maximum(valid[0].sum(), 1.0)


def r2_per_step(spec, params, traj, stats, t, horizon) -> dict:
    """Validation R^2 of next states and rewards per horizon step; NaN for a step that no window reaches."""
    report = {"r2_state": [], "r2_reward": [], "mse_state": []}
    outputs = jax.device_get(jax.jit(lambda *a: multistep(spec, *a, horizon))(params, traj, stats, t))
    next_states, rewards = np.asarray(traj.next_states), np.asarray(traj.rewards)
    for next_state, reward, valid, row in zip(*outputs):
        m = valid > 0
        if not m.any():
            for values in report.values():
                values.append(float("nan"))
            continue
        true_s, true_r = next_states[row][m], rewards[row][m]
        pred_s, pred_r = next_state[m], reward[m]
        ss_res = ((pred_s - true_s) ** 2).sum(0)
        ss_tot = ((true_s - true_s.mean(0)) ** 2).sum(0) + 1e-12
        report["r2_state"].append(float(np.mean(1 - ss_res / ss_tot)))
        report["r2_reward"].append(float(1 - ((pred_r - true_r) ** 2).sum() / (((true_r - true_r.mean()) ** 2).sum()
                                                                               + 1e-12)))
        report["mse_state"].append(float(((pred_s - true_s) ** 2).mean()))
    return report


def dynamics_spec(cfg: WorldModelConfig, obs_dim: int, action_dim: int) -> DynamicsSpec:
    return DynamicsSpec(obs_dim, action_dim, cfg.history, cfg.lstm_layers, cfg.lstm_hidden, cfg.gru_hidden,
                        cfg.dropout, cfg.refinement, resolve_schedule(cfg.lstm_schedule))


def dynamics_optimizer(cfg: WorldModelConfig) -> optax.GradientTransformation:
    schedule = optax.cosine_decay_schedule(cfg.lr, cfg.max_epochs * cfg.steps_per_epoch)
    return optax.chain(optax.clip_by_global_norm(cfg.grad_clip), optax.adamw(schedule, weight_decay=cfg.weight_decay))


def make_dynamics_epoch(cfg: WorldModelConfig, spec: WorldModelSpec, optimizer: optax.GradientTransformation):
    """The jitted epoch of `steps_per_epoch` updates; the data are arguments so XLA does not embed them as constants."""

    @jax.jit
    def epoch(params, opt_state, key, traj, stats, rows):
        def step(carry, key):
            params, opt_state = carry
            k_rows, k_drop = jax.random.split(key)
            t = rows[jax.random.randint(k_rows, (cfg.batch_size,), 0, rows.shape[0])]
            loss, grads = jax.value_and_grad(dynamics_loss, argnums=1)(spec, params, traj, stats, t, cfg.horizon,
                                                                        k_drop)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), loss

        (params, opt_state), losses = jax.lax.scan(step, (params, opt_state),
                                                   jax.random.split(key, cfg.steps_per_epoch))
        return params, opt_state, losses.mean()

    return epoch


def train_dynamics(cfg: WorldModelConfig, spec: WorldModelSpec, traj, stats, train_rows, val_rows, key, log):
    _, params = init_dynamics(spec.dynamics, key)
    optimizer = dynamics_optimizer(cfg)
    epoch = make_dynamics_epoch(cfg, spec, optimizer)
    train_rows_dev = jnp.asarray(train_rows)

    val_t = jnp.asarray(val_rows[np.random.default_rng(cfg.seed).permutation(len(val_rows))[:cfg.val_windows]])
    val_loss_fn = jax.jit(lambda *a: dynamics_loss(spec, *a, cfg.horizon, None))
    opt_state = optimizer.init(params)
    best = (np.inf, params, 0)
    history = []
    tic = time.perf_counter()
    for e in range(1, cfg.max_epochs + 1):
        key, sub = jax.random.split(key)
        params, opt_state, train_loss = epoch(params, opt_state, sub, traj, stats, train_rows_dev)
        val_loss = float(val_loss_fn(params, traj, stats, val_t))
        if not np.isfinite(val_loss):
            raise FloatingPointError(f"world model validation loss became {val_loss} in epoch {e}")
        seconds = time.perf_counter() - tic  # since training began: the first epoch's includes compiling
        history.append({"epoch": e, "train_loss": float(train_loss), "val_loss": val_loss, "seconds": seconds})
        log(f"  dynamics epoch {e}: train {float(train_loss):.4f}  val {val_loss:.4f}  ({seconds:.1f} s)")
        if val_loss < best[0]:
            best = (val_loss, params, e)
        elif e - best[2] >= cfg.patience:
            log(f"  early stop: no better validation loss since epoch {best[2]}")
            break
        if cfg.time_limit_minutes and seconds > 60 * cfg.time_limit_minutes:
            log(f"  time limit of {cfg.time_limit_minutes} min reached after epoch {e}")
            break
    return best[1], history, r2_per_step(spec, best[1], traj, stats, val_t, cfg.horizon), best[2]


def train_vae(cfg: WorldModelConfig, spec: WorldModelSpec, traj, train_rows, key, log):
    net = spec.vae_net
    params = net.init(key, jnp.zeros((1, net.input_dim)))
    optimizer = optax.adam(cfg.vae_lr)
    rows = jnp.asarray(train_rows)
    x_all = jnp.concatenate([traj.states, traj.actions], -1)

    @jax.jit
    def run(params, opt_state, key, x_all, rows):  # the data as arguments, not as embedded constants
        def step(carry, key):
            params, opt_state = carry
            k_rows, k_z = jax.random.split(key)
            x = x_all[rows[jax.random.randint(k_rows, (cfg.vae_batch_size,), 0, rows.shape[0])]]
            (loss, _), grads = jax.value_and_grad(lambda p: vae_loss(net, p, x, k_z, cfg.vae_kl_weight),
                                                  has_aux=True)(params)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), loss

        (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), jax.random.split(key, cfg.vae_steps))
        return params, losses

    params, losses = run(params, optimizer.init(params), key, x_all, rows)
    losses = np.asarray(losses)
    log(f"  VAE: loss {losses[:100].mean():.3f} -> {losses[-100:].mean():.3f} over {cfg.vae_steps} steps")
    return params, {"vae_loss_first": float(losses[:100].mean()), "vae_loss_last": float(losses[-100:].mean())}


def fit(cfg: WorldModelConfig, arrays: dict, env: EnvSpec, log=print) -> tuple[WorldModel, WorldModelSpec, dict]:
    """Train dynamics and VAE on the merged flat arrays; returns the frozen model and its report."""
    tic = time.perf_counter()
    obs = arrays["observations"]
    mean, std = obs.mean(0).astype(np.float32), (obs.std(0) + 1e-3).astype(np.float32)
    traj = make_trajectories(arrays, mean, std)
    start = np.asarray(traj.episode_start)
    has_next = np.asarray(traj.has_next) > 0
    is_val = split_episodes(start, cfg.val_fraction, cfg.seed)
    train_rows = np.flatnonzero(has_next & ~is_val).astype(np.int32)
    val_rows = np.flatnonzero(has_next & is_val).astype(np.int32)
    if len(val_rows) == 0:
        val_rows = train_rows
    spec = WorldModelSpec(dynamics_spec(cfg, env.obs_dim, env.action_dim), cfg.vae_hidden, cfg.vae_latent,
                          cfg.vae_kl_weight)
    stats = target_stats(traj, train_rows)
    key_dyn, key_vae = jax.random.split(jax.random.PRNGKey(cfg.seed))
    log(f"world model for {env.gym_id}: {len(train_rows)} training rows, {len(val_rows)} validation rows")
    dyn_params, history, r2, best_epoch = train_dynamics(cfg, spec, traj, stats, train_rows, val_rows, key_dyn, log)
    dyn_seconds = time.perf_counter() - tic
    vae_params, vae_report = train_vae(cfg, spec, traj, train_rows, key_vae, log)
    wm = WorldModel(dyn_params, vae_params, jnp.asarray(mean), jnp.asarray(std), stats)
    report = {"env": env.gym_id, "train_rows": len(train_rows), "val_rows": len(val_rows),
              "best_epoch": best_epoch, "epochs": history, **r2, **vae_report,
              "dynamics_seconds": dyn_seconds, "total_seconds": time.perf_counter() - tic,
              "lstm_schedule": spec.dynamics.lstm_schedule,  # the one training ran on: the times depend on it
              "device": jax.devices()[0].device_kind}
    log(f"  validation R^2 per horizon step: states {np.round(r2['r2_state'], 3).tolist()}, "
        f"rewards {np.round(r2['r2_reward'], 3).tolist()}")
    return wm, spec, report


def world_model_for(config: TrainConfig, wm_cfg: WorldModelConfig, log=print, loaded: tuple | None = None):
    """The cached world model for this config, trained first if needed; `loaded` is reused as in load_trajectories."""
    pairs = sources(config, wm_cfg)
    env = config.env or (parse_dataset_name(config.dataset)[0].name if config.dataset and not
                         config.dataset.startswith("minari:") else "")
    try:
        arrays, spec_env, files = load_trajectories(pairs, env, loaded)
    except DatasetError as error:
        raise DatasetError(f"world model training data ({pairs}): {error} To train it on other files, set "
                           f"--world_model.datasets '[]' --world_model.dataset_paths '[a.hdf5,b.hdf5]'.") from error
    digest = data_digest(arrays)
    folder, cached = lookup(wm_cfg, digest, spec_env.name)
    if cached is not None:
        log(f"reusing the world model in {folder}")
        return (*cached, folder)
    check_writable(folder)
    # One process trains an entry; another that needs it waits, then reads what the first one saved.
    lock = RunLock.acquire(folder.parent, training_lock_name(folder), wait=lambda owner: log(
        f"waiting for {owner}, which trains this world model ({folder})"))
    try:
        folder, cached = lookup(wm_cfg, digest, spec_env.name)
        if cached is not None:
            log(f"reusing the world model in {folder}, trained meanwhile by the process waited for")
            return (*cached, folder)
        with stopping.during("training the world model (stage 1): no cache entry was written, and the next run "
                             "trains it again"):
            wm, spec, report = fit(wm_cfg, arrays, spec_env, log)
        report["datasets"] = files
        report["data_sha256"] = digest
        save_or_keep(folder, wm, spec, report)
    finally:
        lock.release()
    log(f"world model saved to {folder}")
    return wm, spec, report, folder


def main(argv=None):
    config = load_config(StageOneConfig, ("world_model",), argv, starts_run=False)
    return world_model_for(config, config.world_model)


if __name__ == "__main__":
    run_main(main)
