"""The world-model cache: a trained model saved in <cache_dir>/<env>-<fingerprint>/ and loaded back.

The fingerprint covers the settings, environment, data content and FORMAT, not data paths or the LSTM schedule.
The manifest (sha256 of model.msgpack, spec.json, report.json, and of its own list of them) is written last, so a
folder with one holds a whole entry; a damaged entry is a CacheError naming the file, never silently retrained. A
trained model whose entry cannot be written is saved to a temporary cache folder that the error names (`save_or_keep`).
While a process trains an entry it holds `<entry>.lock` beside it; another process that needs the entry waits for
it, then reads the entry (`world_model.train.world_model_for`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import tempfile
from pathlib import Path

import flax.serialization
import jax
import numpy as np

from offrl.cli import ExpectedError
from offrl.run_dir import DECODE_ERRORS, checksum, write_atomic
from world_model.dynamics import DynamicsSpec
from world_model.lstm import resolve_schedule
from world_model.model import WorldModel, WorldModelSpec, initial_world_model

# In the fingerprint, so an entry of an earlier format is a miss.
FORMAT = 3
ENTRY_FILES = ("model.msgpack", "spec.json", "report.json")
MANIFEST = "manifest.json"
NOT_FINGERPRINTED = ("cache_dir", "lstm_schedule")
DATA_LOCATIONS = ("datasets", "dataset_paths")


class CacheError(ExpectedError):
    """A cache entry or folder that cannot be used; the message names it and says what to do."""


def data_digest(arrays: dict) -> str:
    """sha256 of the arrays a model trains on: every array's name, dtype, shape and bytes, in name order."""
    digest = hashlib.sha256()
    for key in sorted(arrays):
        value = np.ascontiguousarray(arrays[key])
        digest.update(json.dumps([key, value.dtype.str, list(value.shape)]).encode())
        digest.update(value.data)
    return digest.hexdigest()


def fingerprint(wm, digest: str, env: str) -> str:
    settings = {k: v for k, v in dataclasses.asdict(wm).items() if k not in NOT_FINGERPRINTED + DATA_LOCATIONS}
    blob = json.dumps({"format": FORMAT, "env": env, "settings": settings, "data": digest}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def lookup(wm, digest: str, env: str) -> tuple[Path, tuple[WorldModel, WorldModelSpec, dict] | None]:
    """The cache folder for these settings and data, and its (model, spec, report), or None on a miss."""
    folder = Path(wm.cache_dir).expanduser() / f"{env}-{fingerprint(wm, digest, env)}"
    if not (folder / MANIFEST).exists():
        return folder, None
    return folder, load(folder, resolve_schedule(wm.lstm_schedule))


def training_lock_name(folder: Path) -> str:
    """The lock file, beside an entry, of the one process that trains it."""
    return f"{folder.name}.lock"


def check_writable(folder: Path) -> None:
    """A CacheError unless `folder` (an entry) could be made and written: checked on the cache folder before
    training a model that could not be kept, so a stage 1 stopped before its end leaves no empty entry folder."""
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        if folder.exists() and not folder.is_dir():
            raise NotADirectoryError(f"{folder} is a file")
        with tempfile.TemporaryFile(dir=folder.parent):
            pass
    except OSError as error:
        raise CacheError(f"world-model cache folder {folder} cannot be written ({error.strerror or error}), so "
                         f"stage 1 would train a model it cannot keep; pass a writable --world_model.cache_dir"
                         ) from None


def entry_files(wm: WorldModel, spec: WorldModelSpec, report: dict) -> dict[str, bytes]:
    raw = dataclasses.asdict(spec)
    raw["dynamics"].pop("lstm_schedule")
    return {"model.msgpack": flax.serialization.msgpack_serialize(flax.serialization.to_state_dict(wm)),
            "spec.json": json.dumps(raw).encode(), "report.json": json.dumps(report, indent=2).encode()}


def manifest_sum(version, sums: dict) -> str:
    """The manifest's checksum of its own contents, so a changed manifest is told from a changed file."""
    return checksum(json.dumps({"format": version, "sha256": sums}, sort_keys=True).encode())


def manifest(files: dict[str, bytes]) -> bytes:
    sums = {name: checksum(data) for name, data in files.items()}
    return json.dumps({"format": FORMAT, "sha256": sums, "manifest_sha256": manifest_sum(FORMAT, sums)},
                      indent=2).encode()


def save(folder: Path, wm: WorldModel, spec: WorldModelSpec, report: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / MANIFEST).unlink(missing_ok=True)  # an overwrite cut short is then a miss, not a checksum error
    files = entry_files(wm, spec, report)
    for name, data in files.items():
        write_atomic(folder / name, data)
    write_atomic(folder / MANIFEST, manifest(files))


def save_or_keep(folder: Path, wm: WorldModel, spec: WorldModelSpec, report: dict) -> None:
    """`save`, or where the entry cannot be written (the folder made read-only, a full disk), the same entry in a
    fresh temporary cache folder and a CacheError that names it and says how to reuse it: a trained model is
    never thrown away."""
    try:
        save(folder, wm, spec, report)
        return
    except OSError as error:
        reason = f"{error.strerror or error} writing {error.filename or folder}"
    shutil.rmtree(folder, ignore_errors=True)  # the entry holds no manifest: nothing in it can be used
    kept = Path(tempfile.mkdtemp(prefix="offrl-world-models-")) / folder.name
    try:
        save(kept, wm, spec, report)
    except OSError as error:
        raise CacheError(f"world-model cache entry {folder} could not be written ({reason}), nor a copy in {kept} "
                         f"({error.strerror or error}): the trained model is lost; free space or pass a writable "
                         f"--world_model.cache_dir") from None
    raise CacheError(f"world-model cache entry {folder} could not be written ({reason}); the trained model is kept in "
                     f"{kept}: reuse it with --world_model.cache_dir {kept.parent}, or move {kept} into "
                     f"{folder.parent} once it is writable")


def damaged(path: Path, what: str) -> CacheError:
    return CacheError(f"{path}: {what}; delete {path.parent} to retrain the world model on the next run, or pass "
                      f"another --world_model.cache_dir")


def verified_files(folder: Path) -> dict[str, bytes]:
    """The bytes of the entry's files, each checked against the manifest's sha256."""
    path = folder / MANIFEST
    try:
        held = json.loads(path.read_bytes())
        version, sums = held["format"], held["sha256"]
    except (OSError, *DECODE_ERRORS) as error:
        raise damaged(path, f"not a readable manifest ({type(error).__name__}: {error})") from None
    if version != FORMAT:
        raise damaged(path, f"an entry of format {version}, made by another version of this project (it reads "
                            f"format {FORMAT})")
    # entries written before the manifest summed itself have no such field; theirs are checked file by file only
    if "manifest_sha256" in held and held["manifest_sha256"] != manifest_sum(version, sums):
        raise damaged(path, "checksum mismatch: the manifest was changed after it was written")
    files = {}
    for name in ENTRY_FILES:
        try:
            files[name] = (folder / name).read_bytes()
        except OSError as error:
            raise damaged(folder / name, f"not readable ({error.strerror or error})") from None
        if checksum(files[name]) != sums.get(name):
            raise damaged(folder / name, f"checksum mismatch ({len(files[name])} bytes): changed or truncated "
                                         f"after it was written")
    return files


def spec_from_json(data: bytes, lstm_schedule: str) -> WorldModelSpec:
    raw = json.loads(data)
    dynamics = {k: v for k, v in raw.pop("dynamics").items() if k != "lstm_schedule"}
    return WorldModelSpec(DynamicsSpec(**dynamics, lstm_schedule=lstm_schedule), **raw)


def model_from_msgpack(spec: WorldModelSpec, data: bytes) -> WorldModel:
    state = flax.serialization.msgpack_restore(data)
    # Only the template's structure is read, so eval_shape spares the initialisation.
    return flax.serialization.from_state_dict(jax.eval_shape(lambda: initial_world_model(spec)), state)


def decoded(path: Path, decode, data: bytes):
    """decode(data); bytes that match the manifest yet do not decode were written by another version of the code."""
    try:
        return decode(data)
    except DECODE_ERRORS as error:
        raise damaged(path, f"does not decode to this version's world model ({type(error).__name__}: {error})"
                      ) from None


def load(folder: Path, lstm_schedule: str = "layers") -> tuple[WorldModel, WorldModelSpec, dict]:
    """The verified entry in `folder`, its spec set to run the LSTM on `lstm_schedule`."""
    folder = Path(folder)
    files = verified_files(folder)
    spec = decoded(folder / "spec.json", lambda data: spec_from_json(data, lstm_schedule), files["spec.json"])
    wm = decoded(folder / "model.msgpack", lambda data: model_from_msgpack(spec, data), files["model.msgpack"])
    return wm, spec, decoded(folder / "report.json", json.loads, files["report.json"])
