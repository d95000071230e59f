"""What every algorithm's config holds (`TrainConfig`, the shared fields: data, seeds, schedule, evaluation and
outputs), and the value checks that config classes' `validate()` methods use (each raises `FieldError` with the
field's own name; `offrl.config.validate_config` names it dotted)."""

import math
import os
from dataclasses import dataclass, field
from typing import ClassVar

from offrl.config import FieldError
from offrl.envs import env_spec, parse_dataset_name

WANDB_MODES = ("online", "offline", "disabled")
SEED_LOOP_MODES = ("auto", "on", "off")
EVAL_BACKENDS = ("gymnasium", "mjx")


@dataclass
class TrainConfig:
    """Fields every algorithm shares: data, seeds, schedule, evaluation and outputs."""

    dataset: str = ""  # D4RL name such as hopper-medium-v2, or "minari:<id>" for a local Minari dataset
    dataset_path: str = ""  # any D4RL-format hdf5 file or Minari folder; overrides the name's location
    env: str = ""  # hopper | halfcheetah | walker2d; empty: from the dataset name or file metadata
    seed: int = 0  # seeds seed, seed + 1, ..., seed + num_seeds - 1 are trained
    num_seeds: int = 1  # independent seeds trained together in one vmapped program
    num_devices: int = 0  # devices the seeds are split over (0: the most that split num_seeds evenly)
    # auto | on | off: the seeds one after another, so seed k's bits do not depend on num_seeds (auto: on a CPU)
    seed_loop: str = "auto"
    num_epochs: int = 1000
    updates_per_epoch: int = 1000  # gradient updates inside one jitted epoch
    scan_unroll: int = 1  # unroll factor of the update scan: a speed knob, the updates are the same
    eval_every: int = 5  # epochs between evaluations (and checkpoints)
    eval_episodes: int = 10  # episodes per seed
    eval_seed: int = 42  # episode j of every evaluation resets its environment with seed eval_seed + j (CORL's 42)
    eval_backend: str = "gymnasium"  # gymnasium (MuJoCo C, the reference) | mjx (one jitted program, offrl/mjx_envs.py)
    # Stop after the epoch that ends past this many minutes of this process (compiling included) and write the final
    # outputs; `--resume` continues to num_epochs. 0: no limit.
    time_limit_minutes: float = 0.0
    normalize_states: bool = True
    output_dir: str = "runs"
    run_name: str = ""  # empty: <algorithm>-<dataset>-seed<seed>-<time>
    wandb_mode: str = "offline"  # online | offline | disabled; offline: `wandb sync` uploads the runs later
    wandb_project: str = "morebrac"
    # wandb groups a run's seeds, one wandb run each; empty: <algorithm>-<dataset> (a sweep's setting appended)
    wandb_group: str = ""
    wandb_name: str = ""  # the seeds' wandb runs are <wandb_name>-seed<k>; empty: the run folder's name
    resume: str = ""  # a run folder: continue it from its last checkpoint with its saved config
    # A hyperparameter grid trained beside the seeds: section.field=v1,v2,... per swept field (docs/sweeps.md)
    sweep: list[str] = field(default_factory=list)

    algorithm: ClassVar[str] = ""  # the algorithm a subclass trains, as its run folders name it
    # A subclass's dotted fields that, like RESUME_OVERRIDES, change how it runs and not what it trains.
    resume_overrides: ClassVar[tuple[str, ...]] = ()
    # Dotted fields that existed once, with why they went ({field: reason}). None changed what a run trains, so a
    # config file's value is dropped on load (older run folders hold them); the command line refuses them.
    retired_fields: ClassVar[dict[str, str]] = {}
    # The dotted fields `--sweep` may vary: floats the algorithm reads as arrays, never in shapes or control flow.
    sweepable: ClassVar[tuple[str, ...]] = ()
    # Why a field or a whole section cannot be swept, where its type alone does not say (offrl.sweep.refusal).
    sweep_refusals: ClassVar[dict[str, str]] = {}
    # CORL's keys of this algorithm ({key: offrl.corl.Key}), read by --config_path and as flag aliases; {}: CORL
    # does not have it. `corl_hints`: CORL keys named in unknown-option errors only (those of a section it reuses).
    corl_keys: ClassVar[dict] = {}
    corl_hints: ClassVar[dict] = {}

    def validate(self) -> None:
        for name in ("num_seeds", "num_epochs", "updates_per_epoch", "scan_unroll", "eval_every", "eval_episodes"):
            at_least(self, name, 1)
        at_least(self, "num_devices", 0)
        if not (math.isfinite(self.time_limit_minutes) and self.time_limit_minutes >= 0):
            raise FieldError("time_limit_minutes", f"must be 0 (no limit) or more, got {self.time_limit_minutes!r}")
        one_of(self, "wandb_mode", WANDB_MODES)
        one_of(self, "seed_loop", SEED_LOOP_MODES)
        one_of(self, "eval_backend", EVAL_BACKENDS)
        if any(sep and sep in self.run_name for sep in ("/", "\\", os.sep, os.altsep)) or self.run_name in (".", ".."):
            raise FieldError("run_name", f"must be a folder name without path separators (the folder is made in "
                                         f"output_dir), got {self.run_name!r}")
        if self.env:
            try:
                env_spec(self.env)
            except ValueError as error:
                message = str(error).removeprefix("unknown environment ")
                if corl_dataset_name(self.env):
                    message += f"; CORL's env names a dataset, which is --dataset {self.env} here"
                raise FieldError("env", message) from None
        if self.dataset.startswith("minari:"):
            if not self.dataset.removeprefix("minari:"):
                raise FieldError("dataset", "'minari:' needs a dataset id after the colon, e.g. "
                                            "'minari:mujoco/hopper/medium-v0'")
        elif self.dataset and not (self.dataset_path and self.env):  # the name tells the environment
            try:
                parse_dataset_name(self.dataset)
            except ValueError as error:
                raise FieldError("dataset", str(error).removeprefix("unknown dataset name ")) from None


def corl_dataset_name(text: str) -> bool:
    """Whether `text` is a D4RL dataset name, as CORL's TD3+BC and IQL take in their `env`."""
    try:
        parse_dataset_name(text)
    except ValueError:
        return False
    return True


def at_least(obj, name: str, low) -> None:
    value = getattr(obj, name)
    if not value >= low:
        raise FieldError(name, f"must be at least {low}, got {value!r}")


def in_range(obj, name: str, low, high, low_open: bool = False, high_open: bool = False) -> None:
    """low <= value <= high, with open ends where asked: "(0, 1]" is in_range(obj, name, 0, 1, low_open=True)."""
    value = getattr(obj, name)
    ok = (value > low if low_open else value >= low) and (value < high if high_open else value <= high)
    if not ok:
        interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise FieldError(name, f"must be in {interval}, got {value!r}")


def positive_finite(obj, *names: str) -> None:
    """Learning rates and other scales: finite and above 0."""
    for name in names:
        value = getattr(obj, name)
        if not (math.isfinite(value) and value > 0):
            raise FieldError(name, f"must be a finite number above 0, got {value!r}")


def one_of(obj, name: str, choices) -> None:
    value = getattr(obj, name)
    if value not in choices:
        raise FieldError(name, f"must be one of {', '.join(map(repr, choices))}, got {value!r}")


def check_td_learning(p, learning_rates: tuple[str, ...], width_fields: tuple[str, ...] = ("hidden_dim",
                                                                                            "num_layers")) -> None:
    """The checks every actor-critic's params share: finite positive learning rates, sizes of at least 1, gamma
    and the Polyak rate tau in (0, 1]."""
    positive_finite(p, *learning_rates)
    for name in (*width_fields, "batch_size"):
        at_least(p, name, 1)
    in_range(p, "gamma", 0, 1, low_open=True)
    in_range(p, "tau", 0, 1, low_open=True)
