"""A run's folder: resolved config, metrics (JSONL), final scores, checkpoints, actors, and wandb.

    runs/<name>/config.yaml         the resolved config, rewritten when `--resume` changes a field (num_epochs, the
                                    time limit): what the run now is; `--resume runs/<name>` reads it back
    runs/<name>/run.json            what the folder holds: {"algorithm": <the config class's `algorithm`>}
    runs/<name>/metrics.jsonl       one line per epoch (training means) and per evaluation, per-seed lists
    runs/<name>/checkpoint.msgpack  the training state of all seeds after the last evaluation, with a checksum
    runs/<name>/final_scores.json   per-seed and mean +/- std normalised score and return of the last evaluation,
                                    the epoch and updates reached, the configured ones, and whether the time limit
                                    stopped the run before them (`stopped_at_time_limit`)
    runs/<name>/actor_seed<k>.npz   the final actors, usable as `offrl.collect --policy`

A sweep's folder (offrl/sweep.py) holds config.yaml, run.json, metrics.jsonl (every member) and the checkpoint of
all members, sweep.json, and per setting a subfolder laid out as above whose run.json names the sweep.

A folder is never reused by a new run: a `--run_name` whose folder holds a run is refused (`--resume` continues
it), unless the run there stopped before its first epoch (config.yaml and run.json only). One process at a time
writes a folder: `run.lock` holds an exclusive lock (flock) and the owner's pid, host and start time while a run
trains there; a second process is refused naming them, and a lock left by a process that ended without releasing
it (killed, or its host lost) is taken over with a note. A checkpoint is
`CHECKPOINT_MAGIC`, the sha256 of the payload, then the payload (msgpack of the state, the epoch and the
algorithm); `read_checkpoint` checks all three and names the file in every error.
"""

from __future__ import annotations

import dataclasses
import errno
import fcntl
import hashlib
import json
import os
import secrets
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Self

import flax.serialization
import flax.traverse_util
import msgpack
import numpy as np
import yaml

from offrl import corl
from offrl.cli import ExpectedError, warn
from offrl.config import CommandLineValue, ConfigError, build_config, parse_options, read_file
from offrl.datasets import dataset_label
from offrl.sweep import check_sweep

CHECKPOINT_MAGIC = b"OFFRL-CHECKPOINT-1\n"
# What flax's msgpack_restore (and json.loads) raise on bytes that are not what was written: garbage, not a bug.
DECODE_ERRORS = (ValueError, TypeError, KeyError, IndexError, msgpack.exceptions.UnpackException)
# The files a run writes: a folder holding any of them holds a run.
RUN_FILES = ("config.yaml", "run.json", "metrics.jsonl", "checkpoint.msgpack", "final_scores.json")
WANDB_RUNS = "wandb_runs.json"  # {seed: wandb run id} of a folder's wandb runs, reused when the run resumes
LOCK_FILE = "run.lock"
# WANDB_MODE values wandb itself accepts, as this project's wandb_mode
WANDB_ENV_MODES = {"online": "online", "run": "online", "offline": "offline", "dryrun": "offline",
                   "disabled": "disabled"}


class RunDirError(ExpectedError):
    """A run folder or checkpoint that cannot be used as asked; the message names it."""


def seed_values(record: dict, k: int, num_seeds: int) -> dict:
    """What seed k's wandb run logs of a metrics record: its entry of the per-seed lists (the mean of a list
    entry), the numbers every seed shares (epoch, updates/s), the mean of other lists."""
    values = {}
    for key, value in record.items():
        if isinstance(value, list) and len(value) == num_seeds:
            values[key] = float(np.mean(value[k]))
        elif isinstance(value, (int, float, list)):
            values[key] = float(np.mean(value))
    return values


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (np.ndarray, np.generic)):
        return value.tolist()
    return value


def holds_run(folder: Path) -> bool:
    return any((Path(folder) / name).exists() for name in RUN_FILES)


def never_trained(folder: Path) -> bool:
    """A run folder whose run stopped before its first epoch (config.yaml and run.json only): nothing to lose."""
    folder = Path(folder)
    return holds_run(folder) and not any((folder / name).exists() for name in RUN_FILES[2:])


def unwritable(folder: Path) -> str:
    """Why `folder` could not be made or written, or '': checked on its nearest existing ancestor, making nothing."""
    existing = Path(folder).absolute()
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        return f"{existing} is a file, not a folder"
    if not os.access(existing, os.W_OK | os.X_OK):
        return f"{existing} is not writable"
    return ""


def folder_algorithm(folder: Path) -> str:
    """The algorithm of the run in `folder` as its run.json records it ('' where there is none)."""
    meta = Path(folder) / "run.json"
    if not meta.exists():
        return ""
    try:
        return str(json.loads(meta.read_text()).get("algorithm", ""))
    except (json.JSONDecodeError, AttributeError) as error:
        raise RunDirError(f"{meta}: not readable as a run's meta file ({error})") from None


def _sweep_of(folder: Path) -> str:
    """The sweep whose setting `folder` holds, as its run.json names it ('' for any other folder)."""
    try:
        return str(json.loads((Path(folder) / "run.json").read_text()).get("sweep", ""))
    except (OSError, json.JSONDecodeError, AttributeError):
        return ""


# What `--resume DIR` may change: how long the run goes on and how it is run or logged, not what it trains.
RESUME_OVERRIDES = ("num_epochs", "time_limit_minutes", "eval_every", "eval_backend", "num_devices", "scan_unroll",
                    "wandb_mode", "wandb_project", "wandb_group", "wandb_name", "world_model.cache_dir",
                    "world_model.lstm_schedule")
CONFIG_PATH_HELP = ("a CORL config (its configs/offline/<algorithm>/<env>/<dataset>.yaml of this algorithm): "
                    "CORL's keys read as this project's fields; options override it")


def load_config(config_class: type, sections=None, argv: list[str] | None = None, starts_run: bool = True):
    """A script's config (`offrl.config.build_config`) from `--config FILE` and the command line, or with
    `--resume DIR` from that run folder's config.yaml, of which only RESUME_OVERRIDES and the class's
    `resume_overrides` may change. With `starts_run` (a training script) the folder must hold a run of the class's
    algorithm, and the output folder must be writable and the run name free, before any data are read."""
    corl_keys, own = corl.keys_of(config_class), set(flat_fields(config_class()))
    extra = {"config_path": ("FILE", CONFIG_PATH_HELP), **corl.flag_aliases(config_class, own)} if corl_keys else {}
    options = parse_options(config_class, argv, extra, "CORL's config file and names (docs/corl_compat.md)",
                            corl.hints(config_class))
    path, resume = options.pop("config", ""), str(options.pop("resume", ""))
    corl_path, corl_flags = options.pop("config_path", ""), {k: options.pop(k) for k in extra if k in options}
    env_mode = os.environ.get("WANDB_MODE", "")
    if env_mode and "wandb_mode" not in options:  # the environment over the config (file, run's or default)
        if env_mode.lower() not in WANDB_ENV_MODES:
            raise ConfigError(f"WANDB_MODE={env_mode!r} in the environment: expected online, offline or disabled "
                              f"(or unset it and pass --wandb_mode)")
        options["wandb_mode"] = CommandLineValue(WANDB_ENV_MODES[env_mode.lower()])
    if resume and (path or corl_path):
        given = f"--config {path}" if path else f"--config_path {corl_path}"
        raise ConfigError(f"--resume {resume} continues that run with its own config ({resume}/config.yaml); "
                          f"{given} cannot be combined with it (override single fields instead, e.g. "
                          f"--num_epochs N)")
    if path and corl_path:
        raise ConfigError(f"--config {path} and --config_path {corl_path}: give one config file (--config this "
                          f"project's, --config_path CORL's) and override single fields on the command line")
    if resume:
        check_resumable(Path(resume), config_class.algorithm if starts_run else "")
        path = os.path.join(resume, "config.yaml")
    raw, source = read_file(path), path or corl_path or "defaults"
    per_update = {}
    if corl_keys:  # CORL's names: the file's below this project's options, the command line's beside them
        corl_raw, per_update = corl.resolve(config_class, corl_path, corl_flags, options)
        raw = corl_raw if corl_path else raw
    config = build_config(config_class, sections, raw, options, source)
    if per_update:  # CORL's update counts as epochs of the updates_per_epoch just resolved
        options.update(corl.epochs_from_updates(per_update, config.updates_per_epoch))
        config = build_config(config_class, sections, raw, options, source)
    if resume:
        check_resume_overrides(build_config(config_class, sections, raw, {}, source), config, resume)
        config = dataclasses.replace(config, resume=resume)
    if config.sweep:
        check_sweep(config)  # every setting of the grid validated as a plain config with its values
    if starts_run and config_class.algorithm:
        folder = resume or config.output_dir
        reason = unwritable(Path(folder))
        if reason:
            raise RunDirError(f"{'--resume' if resume else 'output_dir'} {folder} cannot be written ({reason}); "
                              f"pass a writable --output_dir")
        if not resume and config.run_name:
            new_run_folder(config, config_class.algorithm)
        if resume or config.run_name:
            check_unlocked(Path(resume or Path(config.output_dir) / config.run_name))
    return config


def flat_fields(config, prefix: str = "") -> dict:
    flat = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            flat.update(flat_fields(value, f"{prefix}{f.name}."))
        else:
            flat[prefix + f.name] = value
    return flat


def check_resume_overrides(saved, asked, resume: str) -> None:
    """`--resume` continues the run its folder holds: only RESUME_OVERRIDES and the config class's own
    `resume_overrides` may differ from its config.yaml."""
    before, after = flat_fields(saved), flat_fields(asked)
    may_change = RESUME_OVERRIDES + type(asked).resume_overrides
    changed = [k for k in after if k not in may_change and after[k] != before.get(k)]
    if changed:
        shown = ", ".join(f"{k} (the run has {before.get(k)!r}, asked {after[k]!r})" for k in changed)
        raise ConfigError(f"--resume {resume} continues that run as it was configured; it cannot change {shown}. "
                          f"On resume only {', '.join(may_change)} may change; start a new run (a new "
                          f"--run_name) for other settings")


def write_atomic(path: Path, data: bytes) -> None:
    """A temp file in the same folder, then renamed over `path`: a reader sees the old file or the new, never part."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except BaseException:  # a full disk or a signal: no partial temp file left beside the intact old one
        tmp.unlink(missing_ok=True)
        raise


def checksum(data: bytes) -> str:
    """The sha256 (hex) that checkpoints and world-model cache entries record of their bytes."""
    return hashlib.sha256(data).hexdigest()


def encode_checkpoint(payload: dict) -> bytes:
    body = flax.serialization.msgpack_serialize(payload)
    return CHECKPOINT_MAGIC + checksum(body).encode() + b"\n" + body


def read_checkpoint(path: Path) -> dict:
    """The payload of a checkpoint file ({"state", "epoch", "algorithm"}), its checksum verified; a RunDirError
    naming the file for anything else (truncated, changed, not a checkpoint)."""
    path = Path(path)
    data = path.read_bytes()
    if not data.startswith(CHECKPOINT_MAGIC):
        raise RunDirError(f"{path}: not a checkpoint of this project's format (no {CHECKPOINT_MAGIC!r} header); "
                          f"start the run again under a new --run_name")
    header, _, body = data[len(CHECKPOINT_MAGIC):].partition(b"\n")
    if header != checksum(body).encode():
        raise RunDirError(f"{path}: checksum mismatch ({len(data)} bytes): the checkpoint was truncated or "
                          f"changed after it was written, so the run cannot resume from it; start it again "
                          f"under a new --run_name")
    try:
        payload = flax.serialization.msgpack_restore(body)
    except DECODE_ERRORS as error:
        raise RunDirError(f"{path}: not a checkpoint of this project ({len(data)} bytes that do not decode: "
                          f"{type(error).__name__}: {error})") from None
    if not isinstance(payload, dict) or not {"state", "epoch"} <= set(payload):
        raise RunDirError(f"{path}: not a checkpoint of this project (no state and epoch in it)")
    return payload


def _shapes(state_dict) -> dict[str, tuple]:
    flat = flax.traverse_util.flatten_dict(state_dict, sep="/") if isinstance(state_dict, dict) else {}
    return {k: tuple(np.shape(v)) for k, v in flat.items()}


def _holder(text: str) -> str:
    """What a lock file's contents say of its owner."""
    try:
        owner = json.loads(text)
        return f"pid {owner['pid']} on {owner['host']}, since {owner['started']}"
    except (ValueError, KeyError, TypeError):
        return "an owner it does not name"


def in_use(folder: Path, owner: str) -> RunDirError:
    """The refusal of a folder whose lock a live process holds; `owner` is the lock file's contents."""
    return RunDirError(f"{folder} is in use by another process ({_holder(owner)}; {Path(folder) / LOCK_FILE}): one "
                       f"process at a time writes a run folder; wait for that one to end, or stop it (a stop signal "
                       f"checkpoints it) and --resume {folder}")


class RunLock:
    """The exclusive lock of a run folder (`LOCK_FILE`) or of another file: an flock, which the system drops when
    its process ends, and the owner's pid, host and start time for the messages. A lock file nobody holds is a
    stale one."""

    def __init__(self, path: Path, fd: int):
        self.path, self.fd = path, fd

    @classmethod
    def acquire(cls, folder: Path, name: str = LOCK_FILE,
                wait: Callable[[str], None] | None = None) -> RunLock:
        """The lock `folder/name`. Held by a live process: a RunDirError, or with `wait`, `wait(owner)` is called
        once and this blocks until the owner lets go."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / name
        while True:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as error:
                if error.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):  # a filesystem without locks
                    warn(f"{path}: the filesystem takes no locks, so nothing keeps a second process out of what it "
                         f"guards; start one run per folder", kind="note")
                    return cls(path, fd)
                if not isinstance(error, BlockingIOError):
                    os.close(fd)
                    raise
                owner = os.pread(fd, 4096, 0).decode(errors="replace")
                if wait is None:
                    os.close(fd)
                    raise in_use(folder, owner) from None
                wait(_holder(owner))
                fcntl.flock(fd, fcntl.LOCK_EX)
            try:
                if os.stat(path).st_ino == os.fstat(fd).st_ino:
                    break  # else its owner released (deleted) it between our open and our lock: open it again
            except FileNotFoundError:
                pass
            os.close(fd)
        stale = os.pread(fd, 4096, 0).decode(errors="replace")
        if stale.strip():
            warn(f"{folder}: took over the lock of {_holder(stale)}, which no longer holds it (the process ended "
                 f"without releasing it)", kind="note")
        owner = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(owner) + "\n").encode(), 0)
        return cls(path, fd)

    def release(self) -> None:
        """Delete the lock file, then let go of it; in a folder that no longer takes writes the file stays, and the
        next owner takes it over as stale."""
        try:
            if os.stat(self.path).st_ino == os.fstat(self.fd).st_ino:
                self.path.unlink()
        except OSError:
            pass
        os.close(self.fd)


def check_unlocked(folder: Path) -> None:
    """A RunDirError when a live process holds `folder`'s lock: checked at load, before any data are read."""
    path = Path(folder) / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise in_use(folder, os.pread(fd, 4096, 0).decode(errors="replace")) from None
    except OSError:  # a filesystem without locks: RunLock.acquire says so
        pass
    finally:
        os.close(fd)


class RunDir:
    def __init__(self, path: Path, config, algorithm: str = "", wandb_group: str = "", wandb_name: str = "",
                 wandb: bool = True, lock: RunLock | None = None):
        """One wandb run per seed (`start_wandb`) unless `wandb` is False or the config disables it or sweeps (a
        sweep's folder: each setting's folder logs its seeds); `wandb_group` and `wandb_name`, where given, stand
        for the config's (a sweep's setting: its own group). `lock` is the folder's, released by `close`."""
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.config = config
        self.algorithm = algorithm
        self._lock = lock
        self._wandb_runs = []  # one per seed, in seed order
        if wandb and config.wandb_mode != "disabled" and not config.sweep:
            self._wandb_runs = self.start_wandb(wandb_group or config.wandb_group or
                                                f"{algorithm}-{dataset_label(config)}",
                                                wandb_name or config.wandb_name or self.path.name)

    def start_wandb(self, group: str, stem: str) -> list:
        """A wandb run per seed k, named <stem>-seed<k>, in `group`, so wandb shows each seed and their mean as
        CORL's runs (one process per seed) do; the ids are kept in WANDB_RUNS, so a resumed run logs to them."""
        import wandb  # slow to import: only when logging to it

        config, ids_file = self.config, self.path / WANDB_RUNS
        seeds = [str(s) for s in range(config.seed, config.seed + config.num_seeds)]
        try:
            ids = json.loads(ids_file.read_text()) if ids_file.exists() else {}
        except json.JSONDecodeError:
            ids = {}
        ids = {seed: ids.get(seed) or secrets.token_hex(4) for seed in seeds}
        write_atomic(ids_file, (json.dumps(ids, indent=2) + "\n").encode())
        # silent, no console capture: one process logs every seed, so each run would show all seeds' output
        settings = wandb.Settings(silent=True, console="off")
        runs = [wandb.init(project=config.wandb_project, group=group, name=f"{stem}-seed{seed}",
                           config={**dataclasses.asdict(config), "seed": int(seed)}, mode=config.wandb_mode,
                           dir=str(self.path), id=ids[seed], resume="allow", reinit="create_new", settings=settings)
                for seed in seeds]
        upload = f"; upload with: wandb sync {self.path / 'wandb'}/offline-run-*" if config.wandb_mode == "offline" \
            else ""
        print(f"wandb ({config.wandb_mode}): {len(runs)} runs, one per seed, in group {group!r} of project "
              f"{config.wandb_project!r}{upload}")
        return runs

    @classmethod
    def create(cls, config, algorithm: str) -> RunDir:
        """A new run's folder (refused where a run is already: `--resume` continues that one), or the folder
        `config.resume` names, checked to hold a run of `algorithm`. A resumed run's config.yaml is rewritten by
        `write_config` once its checkpoint has loaded."""
        folder = Path(config.resume) if config.resume else new_run_folder(config, algorithm)
        lock = RunLock.acquire(folder)
        try:
            if config.resume:
                check_resumable(folder, algorithm)
                return cls(folder, config, algorithm, lock=lock)
            if config.run_name and holds_run(folder) and not never_trained(folder):
                new_run_folder(config, algorithm)  # refused again, now that no other process can write there
            run = cls(folder, config, algorithm, lock=lock)
            run.write_config()
            (run.path / "run.json").write_text(json.dumps({"algorithm": algorithm}) + "\n")
        except BaseException:
            lock.release()
            raise
        return run

    @classmethod
    def open_setting(cls, folder: Path, config, algorithm: str, sweep_folder: Path) -> RunDir:
        """The folder of one setting of the sweep in `sweep_folder` (offrl/sweep.py), made (config.yaml, and a
        run.json that names the sweep) or, when the sweep resumes, opened; its seeds' wandb runs form the group of
        the setting (<group>-<the setting's folder name without its index>)."""
        base, setting = config.wandb_group or f"{algorithm}-{dataset_label(config)}", Path(folder).name
        run = cls(folder, config, algorithm, wandb_group=f"{base}-{setting.partition('-')[2]}",
                  wandb_name=f"{config.wandb_name or Path(sweep_folder).name}-{setting}")
        run.write_config()
        (run.path / "run.json").write_text(json.dumps({"algorithm": algorithm,
                                                       "sweep": str(Path(sweep_folder).name)}) + "\n")
        return run

    def write_config(self) -> None:
        """config.yaml: the resolved config of the run as it now is (`resume` left empty: not part of the run)."""
        fields = {**dataclasses.asdict(self.config), "resume": ""}
        write_atomic(self.path / "config.yaml", yaml.safe_dump(fields, sort_keys=False).encode())

    # metrics
    def log(self, record: dict) -> None:
        record = _jsonable(record)
        with open(self.path / "metrics.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
        for k, wandb_run in enumerate(self._wandb_runs):
            wandb_run.log(seed_values(record, k, len(self._wandb_runs)), step=int(record.get("updates", 0)))

    def metrics(self) -> list[dict]:
        path = self.path / "metrics.jsonl"
        return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []

    def truncate_metrics(self, last_epoch: int) -> None:
        """Drop records after `last_epoch`: a resumed run rewrites what came after its checkpoint."""
        kept = [r for r in self.metrics() if r["epoch"] <= last_epoch]
        with open(self.path / "metrics.jsonl", "w") as f:
            f.writelines(json.dumps(r) + "\n" for r in kept)

    def write_final_scores(self, scores: dict, epoch: int, updates: int, stopped_at_time_limit: bool = False) -> dict:
        """`epoch` and `updates` are those the run reached; the configured ones stand beside them, and
        `stopped_at_time_limit` says whether `time_limit_minutes` stopped the run before them."""
        config = self.config
        summary = {"epoch": epoch, "updates": updates, "configured_epochs": config.num_epochs,
                   "configured_updates": config.num_epochs * config.updates_per_epoch,
                   "stopped_at_time_limit": bool(stopped_at_time_limit),
                   "seeds": list(range(config.seed, config.seed + config.num_seeds))}
        for key, values in scores.items():
            values = np.asarray(values, np.float64)
            summary[key] = {"per_seed": values.tolist(), "mean": float(values.mean()), "std": float(values.std())}
        (self.path / "final_scores.json").write_text(json.dumps(summary, indent=2))
        return summary

    # checkpoints
    @property
    def checkpoint_path(self) -> Path:
        return self.path / "checkpoint.msgpack"

    def save_checkpoint(self, state, epoch: int) -> None:
        """Write atomically, so an interrupted save leaves the previous checkpoint intact."""
        payload = {"state": flax.serialization.to_state_dict(state), "epoch": epoch, "algorithm": self.algorithm}
        write_atomic(self.checkpoint_path, encode_checkpoint(payload))

    def load_checkpoint(self, template):
        """(state shaped like `template`, epochs completed), or (template, 0) when there is none. A checkpoint
        whose arrays do not fit `template` (another algorithm, another architecture) is a RunDirError that says
        what the file holds and what this run builds."""
        if not self.checkpoint_path.exists():
            return template, 0
        payload = read_checkpoint(self.checkpoint_path)
        held, wanted = _shapes(payload["state"]), _shapes(flax.serialization.to_state_dict(template))
        if held != wanted:
            saved = payload.get("algorithm") or folder_algorithm(self.path) or "unknown"
            differ = sorted((k for k in set(held) | set(wanted) if held.get(k) != wanted.get(k)),
                            key=lambda k: ("opt_state" in k, k))  # parameters first, then optimiser moments
            shown = ", ".join(f"{k}: {held.get(k, 'absent')} there, {wanted.get(k, 'absent')} here"
                              for k in differ[:3])
            raise RunDirError(f"{self.checkpoint_path} holds a {saved} state that does not fit the "
                              f"{self.algorithm or 'requested'} run asked for: {len(differ)} of its arrays differ "
                              f"({shown}{', ...' if len(differ) > 3 else ''}); resume it with the script and "
                              f"settings it was trained with")
        return flax.serialization.from_state_dict(template, payload["state"]), int(payload["epoch"])

    def close(self) -> None:
        """Finish the wandb runs and release the folder's lock; again, nothing."""
        for wandb_run in self._wandb_runs:
            wandb_run.finish()
        self._wandb_runs = []
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def new_run_folder(config, algorithm: str) -> Path:
    """output_dir/run_name, refused when a run is there already; without run_name
    <algorithm>-<dataset>-seed<seed>-<time>, made unique."""
    root = Path(config.output_dir)
    if config.run_name:
        folder = root / config.run_name
        if never_trained(folder):
            warn(f"reusing {folder}: the run there stopped before its first epoch", kind="note")
        elif holds_run(folder):
            raise RunDirError(f"{folder} already holds a run ({folder_algorithm(folder) or 'unknown algorithm'}); "
                              f"a new run never reuses a folder: `--resume {folder}` continues that one, or choose "
                              f"another --run_name")
        return folder
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = f"{algorithm}-{dataset_label(config)}-seed{config.seed}-{stamp}"
    folder, n = root / base, 1
    while True:
        try:
            folder.mkdir(parents=True)  # made here, so two runs started in the same second get two folders
            return folder
        except FileExistsError:
            n += 1
            folder = root / f"{base}-{n}"


def check_resumable(folder: Path, algorithm: str) -> None:
    """`folder` holds a run of `algorithm` (nothing is checked when `algorithm` is ''); else a RunDirError saying
    what it holds."""
    folder = Path(folder)
    if not (folder / "config.yaml").exists():
        raise RunDirError(f"--resume {folder}: no config.yaml there; is it a run folder of this project?")
    if not algorithm:
        return
    held = folder_algorithm(folder)
    sweep = _sweep_of(folder)
    if sweep:
        raise RunDirError(f"--resume {folder}: the folder is one setting of the sweep in {folder.parent} (sweep.json "
                          f"there); resume the sweep: --resume {folder.parent}")
    if held and held != algorithm:
        raise RunDirError(f"--resume {folder}: the folder holds a {held} run, and this script trains {algorithm}; "
                          f"resume it with algorithms/{held}.py")
    if not held:
        raise RunDirError(f"--resume {folder}: no run.json there naming the run's algorithm, so there is no run of "
                          f"this project to resume; start the run again under a new --run_name")
    if (folder / "checkpoint.msgpack").exists():  # a damaged checkpoint fails before the data and the compile
        read_checkpoint(folder / "checkpoint.msgpack")
