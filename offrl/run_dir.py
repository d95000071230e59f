"""A run's folder: resolved config, metrics (JSONL), final scores, checkpoints, actors, and wandb.

    runs/<name>/config.yaml         the resolved config; `--resume runs/<name>` reads it back
    runs/<name>/metrics.jsonl       one line per epoch (training means) and per evaluation, per-seed lists
    runs/<name>/checkpoint.msgpack  the training state of all seeds after the last evaluation
    runs/<name>/final_scores.json   per-seed and mean +/- std normalised score and return of the last evaluation,
                                    the epoch and updates reached, the configured ones, and whether the time limit
                                    stopped the run before them (`stopped_at_time_limit`)
    runs/<name>/actor_seed<k>.npz   the final actors, usable as `offrl.collect --policy`
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import flax.serialization
import numpy as np
import yaml

from offrl.config import dataset_label


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (np.ndarray, np.generic)):
        return value.tolist()
    return value


class RunDir:
    def __init__(self, path: Path, config, wandb_name: str = ""):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.config = config
        self._wandb = None
        if config.wandb_mode != "disabled":
            import wandb  # slow to import: only when logging to it

            self._wandb = wandb.init(project=config.wandb_project, name=wandb_name or self.path.name,
                                     config=dataclasses.asdict(config), mode=config.wandb_mode,
                                     dir=str(self.path), resume="allow", id=self.path.name)

    @classmethod
    def create(cls, config, algorithm: str) -> RunDir:
        if config.resume:
            return cls(Path(config.resume), config)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        name = config.run_name or f"{algorithm}-{dataset_label(config)}-seed{config.seed}-{stamp}"
        run = cls(Path(config.output_dir) / name, config)
        with open(run.path / "config.yaml", "w") as f:
            yaml.safe_dump(dataclasses.asdict(config), f, sort_keys=False)
        return run

    # metrics
    def log(self, record: dict) -> None:
        record = _jsonable(record)
        with open(self.path / "metrics.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
        if self._wandb is not None:
            flat = {k: float(np.mean(v)) for k, v in record.items() if isinstance(v, (int, float, list))}
            self._wandb.log(flat, step=int(record.get("updates", 0)))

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
        payload = flax.serialization.msgpack_serialize(
            {"state": flax.serialization.to_state_dict(state), "epoch": epoch})
        tmp = self.checkpoint_path.with_suffix(".tmp")
        tmp.write_bytes(payload)
        os.replace(tmp, self.checkpoint_path)

    def load_checkpoint(self, template):
        """(state shaped like `template`, epochs completed), or (template, 0) when there is none."""
        if not self.checkpoint_path.exists():
            return template, 0
        payload = flax.serialization.msgpack_restore(self.checkpoint_path.read_bytes())
        return flax.serialization.from_state_dict(template, payload["state"]), int(payload["epoch"])

    def close(self) -> None:
        if self._wandb is not None:
            self._wandb.finish()
