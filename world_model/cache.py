"""The world-model cache: a trained model saved in a folder named by what it depends on, and loaded back.

    <cache_dir>/<env>-<fingerprint>/model.msgpack   the frozen WorldModel (flax msgpack)
                                    spec.json       its WorldModelSpec, without the LSTM schedule
                                    report.json     stage 1's report

The fingerprint (`fingerprint`) hashes the world-model settings (all but NOT_FINGERPRINTED, which do not change the
model, and DATA_LOCATIONS, which only say where the data are), the environment, and the content of the data the
model trains on (`data_digest`: a sha256 over the merged arrays' names, dtypes, shapes and bytes). So the same data
read from another path or on another machine hit the cache, a rewritten file with the same arrays too, and one
changed value does not. The LSTM schedule is no part of the model (world_model/lstm.py): an entry stores none and
is loaded to run on the schedule of the config that looks it up.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import flax.serialization
import numpy as np

from world_model.dynamics import DynamicsSpec
from world_model.lstm import resolve_schedule, stack_cell_params
from world_model.model import WorldModel, WorldModelSpec, initial_world_model

# Settings that do not change the trained model: where it is cached, and the order of the LSTM's operations.
NOT_FINGERPRINTED = ("cache_dir", "lstm_schedule")
# Where the training data are found: the key holds the data's content instead (`data_digest`).
DATA_LOCATIONS = ("datasets", "dataset_paths")


def data_digest(arrays: dict) -> str:
    """sha256 of the arrays a model trains on: every array's name, dtype, shape and bytes, in name order."""
    digest = hashlib.sha256()
    for key in sorted(arrays):
        value = np.ascontiguousarray(arrays[key])
        digest.update(json.dumps([key, value.dtype.str, list(value.shape)]).encode())
        digest.update(value.data)
    return digest.hexdigest()


def fingerprint(wm, digest: str, env: str) -> str:
    """What a cached model depends on: its settings (a `WorldModelConfig`, less NOT_FINGERPRINTED and
    DATA_LOCATIONS), its environment and the content of its training data (`data_digest` of the merged arrays)."""
    settings = {k: v for k, v in dataclasses.asdict(wm).items() if k not in NOT_FINGERPRINTED + DATA_LOCATIONS}
    blob = json.dumps({"env": env, "settings": settings, "data": digest}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def lookup(wm, digest: str, env: str) -> tuple[Path, tuple[WorldModel, WorldModelSpec, dict] | None]:
    """The cache folder of a model with the settings `wm` (a `WorldModelConfig`) trained on data of this digest in
    this environment, and that model, its spec (on `wm`'s resolved LSTM schedule) and report when the folder holds
    one (None when not)."""
    folder = Path(wm.cache_dir).expanduser() / f"{env}-{fingerprint(wm, digest, env)}"
    if not (folder / "model.msgpack").exists():
        return folder, None
    return folder, load(folder, resolve_schedule(wm.lstm_schedule))


def save(folder: Path, wm: WorldModel, spec: WorldModelSpec, report: dict) -> None:
    """Write the model last and atomically: a folder with a model.msgpack holds a whole entry."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "report.json").write_text(json.dumps(report, indent=2))
    raw = dataclasses.asdict(spec)
    raw["dynamics"].pop("lstm_schedule")
    (folder / "spec.json").write_text(json.dumps(raw))
    tmp = folder / "model.msgpack.tmp"
    tmp.write_bytes(flax.serialization.msgpack_serialize(flax.serialization.to_state_dict(wm)))
    os.replace(tmp, folder / "model.msgpack")


def load(folder: Path, lstm_schedule: str = "layers") -> tuple[WorldModel, WorldModelSpec, dict]:
    """The model saved in `folder`, its spec set to run the LSTM on `lstm_schedule`, and its report."""
    raw = json.loads((folder / "spec.json").read_text())
    dynamics = {k: v for k, v in raw.pop("dynamics").items() if k != "lstm_schedule"}
    spec = WorldModelSpec(DynamicsSpec(**dynamics, lstm_schedule=lstm_schedule), **raw)
    state = flax.serialization.msgpack_restore((folder / "model.msgpack").read_bytes())
    # A model cached in the per-cell layout (one OptimizedLSTMCell per layer) loads too: the same numbers.
    state["dynamics_params"] = stack_cell_params(state["dynamics_params"], spec.dynamics.lstm_layers)
    wm = flax.serialization.from_state_dict(initial_world_model(spec), state)
    return wm, spec, json.loads((folder / "report.json").read_text())
