"""The world-model cache's integrity: every file checked against the manifest, written atomically with the
manifest last, a cache folder that cannot be written refused before training, damage named in one line."""

import json
import threading

import flax.serialization
import jax
import numpy as np
import pytest

import world_model.train as wm_train
from offrl.cli import run_main
from offrl.train_config import TrainConfig
from world_model import cache
from world_model.cache import CacheError
from world_model.dynamics import DynamicsSpec
from world_model.model import WorldModelSpec, initial_world_model
from world_model.train import WorldModelConfig

SPEC = WorldModelSpec(DynamicsSpec(2, 1, 3, 2, 16, 16, 0.1), 32)
REPORT = {"r2_state": [0.91, 0.82], "r2_reward": [0.7, 0.6]}


def model(seed=0):
    """Random numbers in the arrays of SPEC's model: its shapes traced, nothing initialised or compiled, so a test
    takes milliseconds."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(lambda: initial_world_model(SPEC))
    return jax.tree.map(lambda s: rng.standard_normal(s.shape).astype(s.dtype), shapes)


def entry(tmp_path):
    folder = tmp_path / "hopper-0123"
    cache.save(folder, model(), SPEC, REPORT)
    return folder


def test_save_and_load_round_trip_exactly(tmp_path):
    folder = entry(tmp_path)
    wm, spec, report = cache.load(folder)
    jax.tree.map(np.testing.assert_array_equal, wm, model())
    assert spec == SPEC and report == REPORT
    assert sorted(p.name for p in folder.iterdir()) == sorted([*cache.ENTRY_FILES, cache.MANIFEST])  # no .tmp
    sums = json.loads((folder / cache.MANIFEST).read_text())["sha256"]
    assert sums == {name: cache.checksum((folder / name).read_bytes()) for name in cache.ENTRY_FILES}


def flip(data: bytes) -> bytes:
    middle = len(data) // 2
    return data[:middle] + bytes([data[middle] ^ 0x40]) + data[middle + 1:]


@pytest.mark.parametrize("name", cache.ENTRY_FILES)
@pytest.mark.parametrize("damage", ["flip", "truncate"])
def test_a_damaged_file_is_named_in_one_line(tmp_path, name, damage):
    folder = entry(tmp_path)
    path = folder / name
    data = path.read_bytes()
    path.write_bytes(flip(data) if damage == "flip" else data[: len(data) // 2])
    if (name, damage) == ("model.msgpack", "flip"):  # silent without the checksum: it still decodes
        flax.serialization.msgpack_restore(path.read_bytes())
    with pytest.raises(CacheError) as error:
        cache.load(folder)
    message = str(error.value)
    assert message.startswith(f"{path}: checksum mismatch") and f"delete {folder} " in message
    assert "\n" not in message


def test_consistent_bytes_of_another_version_are_named(tmp_path):
    """A spec.json that matches its manifest but not this code's WorldModelSpec (a renamed field): the file is
    named, not a TypeError from the dataclass."""
    folder = entry(tmp_path)
    raw = json.loads((folder / "spec.json").read_text())
    raw["vae_width"] = raw.pop("vae_hidden")
    files = {name: (folder / name).read_bytes() for name in cache.ENTRY_FILES}
    files["spec.json"] = json.dumps(raw).encode()
    (folder / "spec.json").write_bytes(files["spec.json"])
    (folder / cache.MANIFEST).write_bytes(cache.manifest(files))
    with pytest.raises(CacheError, match=r"spec.json: does not decode to this version's world model \(TypeError"):
        cache.load(folder)


def test_a_manifest_of_another_format_or_unreadable_is_named(tmp_path):
    folder = entry(tmp_path)
    manifest = folder / cache.MANIFEST
    held = json.loads(manifest.read_text())
    manifest.write_text(json.dumps({**held, "format": 1}))
    with pytest.raises(CacheError, match=f"{manifest}: an entry of format 1, made by another version"):
        cache.load(folder)
    manifest.write_text(json.dumps(held)[:20])
    with pytest.raises(CacheError, match=f"{manifest}: not a readable manifest"):
        cache.load(folder)


def test_an_entry_without_a_manifest_is_a_miss(tmp_path):
    """The unchecksummed format 1 (the same three files, no manifest) and a save cut short alike; and format 1's
    folders are not where the current format looks: the format is part of the key."""
    cfg = WorldModelConfig(cache_dir=str(tmp_path))
    folder, hit = cache.lookup(cfg, "digest", "hopper")
    assert hit is None
    cache.save(folder, model(), SPEC, REPORT)
    jax.tree.map(np.testing.assert_array_equal, cache.lookup(cfg, "digest", "hopper")[1][0], model())
    (folder / cache.MANIFEST).unlink()
    assert cache.lookup(cfg, "digest", "hopper") == (folder, None)
    format_2 = cache.fingerprint(cfg, "digest", "hopper")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(cache, "FORMAT", 1)
        assert cache.fingerprint(cfg, "digest", "hopper") != format_2


def test_an_overwrite_cut_short_is_a_miss_not_the_old_entry(tmp_path, monkeypatch):
    """The manifest goes first and comes back last: an entry rewritten with another model and stopped after its
    model.msgpack neither loads the old model's manifest over the new file nor passes for whole."""
    cfg = WorldModelConfig(cache_dir=str(tmp_path))
    folder, _ = cache.lookup(cfg, "digest", "hopper")
    cache.save(folder, model(), SPEC, REPORT)
    write = cache.write_atomic

    def killed_after_the_model(path, data):
        if path.name == "spec.json":
            raise KeyboardInterrupt
        write(path, data)

    monkeypatch.setattr(cache, "write_atomic", killed_after_the_model)
    with pytest.raises(KeyboardInterrupt):
        cache.save(folder, model(seed=1), SPEC, REPORT)
    assert cache.lookup(cfg, "digest", "hopper") == (folder, None)


def test_check_writable_really_writes(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("a file, not a folder")
    for folder in (blocker, blocker / "sub"):  # cannot be made, even by root
        with pytest.raises(CacheError, match=f"world-model cache folder {folder} cannot be written"):
            cache.check_writable(folder)
    cache.check_writable(tmp_path / "new" / "entry")
    assert list((tmp_path / "new").iterdir()) == []  # the probe is gone, and no entry folder is made for it


def test_an_unwritable_cache_is_refused_before_stage_1_trains(tmp_path, hopper_random_file, monkeypatch, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    cfg = WorldModelConfig(dataset_paths=[hopper_random_file], cache_dir=str(blocker / "sub"))

    def no_training(*args, **kwargs):
        raise AssertionError("trained a model the cache cannot keep")

    monkeypatch.setattr(wm_train, "fit", no_training)
    monkeypatch.delenv("OFFRL_DEBUG", raising=False)
    with pytest.raises(SystemExit) as exit_:  # as a script's main would: through run_main
        run_main(lambda argv: wm_train.world_model_for(TrainConfig(dataset_path=hopper_random_file, env="hopper"),
                                                       cfg, log=lambda *_: None), [])
    err = capsys.readouterr().err
    assert exit_.value.code == 1 and len(err.splitlines()) == 1
    assert err.startswith(f"error: world-model cache folder {blocker / 'sub'}/hopper-") and "(Not a directory)" in err
    assert err.rstrip().endswith("pass a writable --world_model.cache_dir")


def test_one_process_trains_an_entry_while_another_waits_then_reads_it(tmp_path, hopper_random_file, monkeypatch):
    """Two stage 1s of the same entry at once (two jobs of a plan, or two plans): one trains, the other waits for
    its lock, then reads the entry it saved. Without the lock both would train, and each fit here would wait for
    the other's waiting in vain."""
    cfg = WorldModelConfig(dataset_paths=[hopper_random_file], cache_dir=str(tmp_path))
    config = TrainConfig(dataset_path=hopper_random_file, env="hopper")
    waiting, fits, logs, results = threading.Event(), [], [], {}

    def fit_once_the_other_waits(*args, **kwargs):
        fits.append(threading.current_thread().name)
        assert waiting.wait(timeout=30), "the second stage 1 did not wait for the first"
        return model(seed=3), SPEC, dict(REPORT)

    def log(line):
        logs.append(line)
        if line.startswith("waiting for pid "):
            waiting.set()

    monkeypatch.setattr(wm_train, "fit", fit_once_the_other_waits)
    threads = [threading.Thread(target=lambda i=i: results.update({i: wm_train.world_model_for(config, cfg, log)}),
                                name=f"stage1-{i}") for i in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    assert len(fits) == 1 and sorted(results) == [0, 1]
    folder = results[0][3]
    assert results[1][3] == folder and (folder / cache.MANIFEST).exists()
    assert sum(line.startswith("waiting for pid ") and str(folder) in line for line in logs) == 1
    assert sum("trained meanwhile by the process waited for" in line for line in logs) == 1
    jax.tree.map(np.testing.assert_array_equal, results[0][0], results[1][0])
    assert not (tmp_path / cache.training_lock_name(folder)).exists()  # released and removed
