"""The outer training loop every algorithm shares.

An algorithm gives pure per-seed functions (`init(key)`, `epoch(state, data)`); this module vmaps them over seeds
(the dataset is an unbatched argument, shared by all seeds), jits one whole epoch, and around it does what happens
between epochs on the host: NaN checks, logging, evaluation, checkpoints, resuming, the time limit and the final
outputs. The programs run the seed axis padded to at least two seeds per device (`offrl.seeds.SeedPlacement`), so
seed k trains to the same bits whatever num_seeds is; everything the loop keeps or shows is of the real seeds.

Time limit (`time_limit_minutes`): the run stops at the end of the first epoch that ends past the limit, counted by
`clock` from the start of `train` in this process (so compiling the first epoch counts, and a resumed run's limit
counts from its resume). It then evaluates (unless that epoch was just evaluated), checkpoints, and writes the
final outputs at the updates it reached, with `stopped_at_time_limit` in final_scores.json; `--resume` continues
it to `num_epochs`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import numpy as np
from tqdm.auto import tqdm

from offrl.cli import ExpectedError
from offrl.config import TrainConfig, dataset_label
from offrl.datasets import Dataset, StateNormalizer, Transitions, dataset_from_arrays, load_dataset
from offrl.evaluation import Evaluator
from offrl.networks import export_actor
from offrl.plotting import plot_learning_curve
from offrl.run_dir import RunDir, read_checkpoint
from offrl.seeds import seed_keys, seed_placement, vmap_seeds

clock = time.monotonic  # what the time limit reads; tests replace it


class Algorithm(NamedTuple):
    name: str
    init: Callable[[jax.Array], Any]  # PRNG key -> state of one seed
    epoch: Callable[[Any, Transitions], tuple[Any, dict]]  # one seed's `updates_per_epoch` updates
    policy_params: Callable[[Any], Any]  # state -> what `act` needs
    act: Callable[[Any, jax.Array], jax.Array]  # (policy params, normalised obs [B, d]) -> actions [B, a]
    warmup_epoch: Callable | None = None  # used instead of `epoch` for the first `warmup_epochs` epochs
    warmup_epochs: int = 0


class TrainingDiverged(ExpectedError, RuntimeError):
    """A loss became NaN or inf: the message says where and what stays of the run."""


def load_training_data(config: TrainConfig, loaded: tuple | None = None) -> tuple[Dataset, StateNormalizer,
                                                                                  Transitions]:
    """The dataset, its state normaliser and the normalised transitions on the default device; `loaded` is
    `load_arrays`' result for the config's dataset when the caller has read the file already."""
    dataset = dataset_from_arrays(*loaded) if loaded else load_dataset(config.dataset, config.dataset_path,
                                                                       config.env)
    obs = dataset.transitions.observations
    normalizer = StateNormalizer.fit(obs) if config.normalize_states else StateNormalizer.identity(obs.shape[1])
    data = jax.device_put(normalizer.apply(dataset.transitions))
    return dataset, normalizer, data


def check_schedule(config: TrainConfig) -> None:
    for name in ("num_seeds", "num_epochs", "updates_per_epoch", "eval_every", "eval_episodes"):
        if getattr(config, name) < 1:
            raise ValueError(f"{name} must be at least 1, got {getattr(config, name)}")
    if not config.time_limit_minutes >= 0:
        raise ValueError(f"time_limit_minutes must be 0 (no limit) or more, got {config.time_limit_minutes}")


def kept_checkpoint(run: RunDir, config: TrainConfig) -> str:
    """What a stopped run keeps, as it is on disk."""
    if run.checkpoint_path.exists():
        epoch = read_checkpoint(run.checkpoint_path)["epoch"]
        return f"The last good checkpoint (epoch {epoch}) stays at {run.checkpoint_path}."
    return (f"No checkpoint was written before it (the first comes with the evaluation at epoch "
            f"{min(config.eval_every, config.num_epochs)}), so there is nothing to resume from; {run.path} keeps "
            f"the metrics so far.")


def train(config: TrainConfig, algorithm: Algorithm, dataset: Dataset, normalizer: StateNormalizer,
          data: Any, extra_outputs: dict | None = None) -> dict:
    """Train all seeds, evaluating and checkpointing every `eval_every` epochs; returns the final scores.

    `data` is whatever the algorithm's epoch reads (a pytree, shared by all seeds); `extra_outputs` are written
    to the run folder's `extra.json` (world-model reports, calibrated thresholds). With `time_limit_minutes` the
    run may stop before `num_epochs` (module docstring); the summary then says so."""
    check_schedule(config)
    started = clock()
    run = RunDir.create(config, algorithm.name)
    placement = seed_placement(config.num_seeds, config.num_devices)
    if placement.num_devices > 1:
        print(f"{config.num_seeds} seeds on {placement.num_devices} devices, "
              f"{config.num_seeds // placement.num_devices} per device")
    data = placement.replicated(data)
    # The programs run the padded seed axis (offrl/seeds.py: never a batch of one); the rest of the loop sees the
    # real seeds only (`placement.unpad`).
    state = jax.jit(vmap_seeds(algorithm.init))(placement.seeds(placement.pad(seed_keys(config))))
    if config.resume:
        state, start = run.load_checkpoint(placement.unpad(state))
        state = placement.pad(state)
    else:
        start = 0
    state = placement.seeds(state)
    if config.resume:
        run.write_config()  # what the run now is: `--resume DIR --num_epochs 6` runs to 6 and says so
        run.truncate_metrics(start)
        print(f"resuming {run.path} after epoch {start} of {config.num_epochs}")
    epoch_fns = {False: jax.jit(vmap_seeds(algorithm.epoch, in_axes=(0, None)), donate_argnums=0)}
    if algorithm.warmup_epochs:
        epoch_fns[True] = jax.jit(vmap_seeds(algorithm.warmup_epoch, in_axes=(0, None)), donate_argnums=0)
    if extra_outputs:
        (run.path / "extra.json").write_text(json.dumps(extra_outputs, indent=2))
    evaluator = Evaluator(dataset.spec, algorithm.act, normalizer, config.num_seeds, config.eval_episodes,
                          config.eval_seed)
    scores, epoch, stopped = None, start, False
    bar = tqdm(range(start + 1, config.num_epochs + 1), initial=start, total=config.num_epochs,
               desc=f"{algorithm.name} {dataset_label(config)}")
    for epoch in bar:
        tic = time.perf_counter()
        state, metrics = epoch_fns[epoch <= algorithm.warmup_epochs](state, data)
        metrics = placement.unpad(jax.device_get(metrics))
        seconds = time.perf_counter() - tic
        for key, value in metrics.items():
            bad = ~np.isfinite(value)
            if bad.any():
                seeds = (config.seed + np.flatnonzero(bad)).tolist()
                raise TrainingDiverged(f"{key} became NaN or inf in epoch {epoch} for seeds {seeds}; stopped. "
                                       + kept_checkpoint(run, config))
        updates = epoch * config.updates_per_epoch
        run.log({"epoch": epoch, "updates": updates, "updates_per_second": config.updates_per_epoch / seconds,
                 **metrics})
        elapsed = clock() - started
        stopped = (config.time_limit_minutes > 0 and elapsed > 60 * config.time_limit_minutes
                   and epoch < config.num_epochs)
        if epoch % config.eval_every == 0 or epoch == config.num_epochs or stopped:
            scores = evaluator(placement.unpad(algorithm.policy_params(state)))
            run.log({"epoch": epoch, "updates": updates, **{f"eval/{k}": v for k, v in scores.items()}})
            run.save_checkpoint(placement.unpad(state), epoch)
            bar.set_postfix(score=f"{scores['normalized_score'].mean():.1f}")
        if stopped:
            bar.close()
            print(f"time limit of {config.time_limit_minutes:g} min reached after epoch {epoch} of "
                  f"{config.num_epochs} ({elapsed / 60:.1f} min in this process): stopped at {updates} of "
                  f"{config.num_epochs * config.updates_per_epoch} updates; continue with --resume {run.path}")
            break
    if scores is None:  # resumed a finished run: evaluate its final state again
        scores = evaluator(placement.unpad(algorithm.policy_params(state)))
    summary = run.write_final_scores(scores, epoch, epoch * config.updates_per_epoch, stopped_at_time_limit=stopped)
    params = jax.device_get(placement.unpad(algorithm.policy_params(state)))
    for k in range(config.num_seeds):
        export_actor(jax.tree.map(lambda x, k=k: x[k], params), normalizer.mean, normalizer.std,
                     run.path / f"actor_seed{config.seed + k}.npz")
    plot_learning_curve(run.metrics(), run.path / "learning_curve.png",
                        title=f"{algorithm.name} on {dataset_label(config)} ({config.num_seeds} seeds)")
    evaluator.close()
    run.close()
    score = summary["normalized_score"]
    print(f"{algorithm.name} {dataset_label(config)}: normalised score {score['mean']:.1f} +/- {score['std']:.1f} "
          f"over {config.num_seeds} seeds after {summary['updates']} updates"
          f"{' (stopped at the time limit)' if stopped else ''} -> {run.path}")
    summary["run_dir"] = str(run.path)
    return summary
