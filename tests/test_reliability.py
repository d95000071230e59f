"""What a user can rely on (README, "Reliability"): stop signals checkpoint and resume exactly, a run folder has one
owner, stage 1's model is never thrown away, config.yaml reads back, and configs that can never work are refused
before any work. The signal, lock and read-only cases run real processes and send real signals."""

import dataclasses
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import typing
from pathlib import Path

import numpy as np
import pytest

from algorithms import iql, morebrac, rebrac
from experiments import registry, tables
from offrl.config import ConfigError, build_config, read_file, validate_config
from offrl.datasets import DatasetError, validate_arrays
from offrl.envs import env_spec
from offrl.policies import SAC_KEYS, load_policy
from offrl.run_dir import LOCK_FILE, RunDir, load_config, read_checkpoint
from offrl.stopping import STOP_SIGNALS, Stopped, exit_status
from offrl.train_config import TrainConfig
from tests.reference import TINY_WORLD_MODEL
from world_model import cache
from world_model import train as wm_train
from world_model.train import StageOneConfig, WorldModelConfig

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--num_epochs", "4", "--updates_per_epoch", "4", "--eval_every", "2", "--eval_episodes", "2",
        "--num_seeds", "2", "--wandb_mode", "disabled", "--rebrac.hidden_dim", "16", "--rebrac.num_layers", "1",
        "--rebrac.batch_size", "32"]  # tests/test_training.py's sizes: its programs are in the compilation cache


# A script's run as its __main__ runs it (offrl.cli.run_main), with `setup` run first and `hook` at every epoch's
# end (offrl.training reads `clock` once when training starts and once after each epoch).
DRIVER = """
import os, signal, sys, time
import offrl.training
from offrl.cli import run_main
from {module} import main
calls = [0]
real_clock = offrl.training.clock
def clock():
    calls[0] += 1
    epoch = calls[0] - 1
{hook}
    return real_clock()
offrl.training.clock = clock
{setup}
run_main(main, sys.argv[1:])
"""


# As root, the driver gives up the capabilities that let it write where permissions say no (dropped from its
# bounding set, they are gone after it execs itself again), so a read-only folder refuses it as it refuses any user.
WITHOUT_ROOT_OVERRIDE = """
import ctypes
if os.geteuid() == 0 and not os.environ.get("OFFRL_TEST_NO_DAC"):
    for capability in (1, 2):  # CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH
        ctypes.CDLL(None).prctl(24, capability, 0, 0, 0)  # PR_CAPBSET_DROP
    os.environ["OFFRL_TEST_NO_DAC"] = "1"
    os.execv(sys.executable, [sys.executable, *sys.orig_argv[1:]])
"""


def start(args, module="algorithms.rebrac", hook="    pass", setup="") -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("OFFRL_DEBUG", None)
    code = DRIVER.format(module=module, hook=hook, setup=setup)
    return subprocess.Popen([sys.executable, "-c", code, *args], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def wait_ready(proc: subprocess.Popen) -> None:
    for line in proc.stdout:
        if line.strip() == "READY":
            return
    raise AssertionError(f"the run ended before its hook: {proc.stderr.read()}")


def finish(proc: subprocess.Popen) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=300)
    return proc.returncode, out, err


def last_line(err: str) -> str:
    assert "Traceback" not in err, err
    return err.strip().splitlines()[-1]


def train_args(data_file, folder: Path, *extra) -> list[str]:
    return ["--dataset_path", data_file, "--output_dir", str(folder.parent), "--run_name", folder.name, *TINY, *extra]


def assert_same_end(a: Path, b: Path) -> None:
    """Two run folders that ended in the same state: the same checkpoint bytes, scores and actors."""
    assert (a / "checkpoint.msgpack").read_bytes() == (b / "checkpoint.msgpack").read_bytes()
    assert (a / "final_scores.json").read_text() == (b / "final_scores.json").read_text()
    for name in ("actor_seed0.npz", "actor_seed1.npz"):
        x, y = np.load(a / name), np.load(b / name)
        assert sorted(x) == sorted(y) and all(np.array_equal(x[k], y[k]) for k in x)


def test_the_stop_signals_are_sigterm_sigint_and_sigusr2():
    assert STOP_SIGNALS == (signal.SIGTERM, signal.SIGINT, signal.SIGUSR2)
    assert [exit_status(s) for s in STOP_SIGNALS] == [143, 130, 140]


def test_sigterm_during_training_checkpoints_at_the_epoch_end_and_resume_ends_byte_identical(tmp_path,
                                                                                             hopper_random_file):
    # The signal comes from this process while the run waits after epoch 3 (not an evaluation epoch: the
    # checkpoint of epoch 2 is older), until its handler has taken it.
    hook = """    if epoch == 3:
        before = signal.getsignal(signal.SIGTERM)
        print("READY", flush=True)
        while signal.getsignal(signal.SIGTERM) is before:
            time.sleep(0.01)"""
    cut, full = tmp_path / "cut", tmp_path / "full"
    proc = start(train_args(hopper_random_file, cut), hook=hook)
    rebrac.main(train_args(hopper_random_file, full))  # meanwhile, uninterrupted, in this process
    wait_ready(proc)
    proc.send_signal(signal.SIGTERM)
    code, _, err = finish(proc)
    assert code == 143, err
    assert last_line(err) == (f"stopped: SIGTERM: checkpoint of epoch 3 of 4 written to {cut / 'checkpoint.msgpack'}; "
                              f"continue with --resume {cut}")
    assert read_checkpoint(cut / "checkpoint.msgpack")["epoch"] == 3
    assert not (cut / "final_scores.json").exists() and not (cut / LOCK_FILE).exists()
    code, _, err = finish(start(["--resume", str(cut)]))
    assert code == 0, err
    assert_same_end(cut, full)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGUSR2], ids=["SIGINT", "SIGUSR2"])
def test_ctrl_c_and_sigusr2_during_training_checkpoint_too(tmp_path, hopper_random_file, monkeypatch, signum):
    # In this process: the signal is sent to it at the end of epoch 1, while train's handlers are in place.
    import offrl.training

    calls, real_clock = [0], offrl.training.clock

    def clock():
        calls[0] += 1
        if calls[0] == 2:
            os.kill(os.getpid(), signum)
        return real_clock()

    monkeypatch.setattr(offrl.training, "clock", clock)
    before = signal.getsignal(signum)
    with pytest.raises(Stopped) as stopped:
        rebrac.main(train_args(hopper_random_file, tmp_path / "cut"))
    assert stopped.value.exit_code == exit_status(signum) and str(stopped.value).startswith(
        f"{signal.Signals(signum).name}: checkpoint of epoch 1 of 4 written to")
    assert read_checkpoint(tmp_path / "cut" / "checkpoint.msgpack")["epoch"] == 1
    assert signal.getsignal(signum) is before  # the handlers are given back


def test_ctrl_c_during_collection_is_one_line_and_writes_nothing(tmp_path):
    out = tmp_path / "data.hdf5"
    setup = """
import offrl.policies
act, n = offrl.policies.RandomPolicy.__call__, [0]
def interrupted(self, obs, rng):
    n[0] += 1
    if n[0] == 200:  # a real signal, sent to this process mid-collection
        os.kill(os.getpid(), signal.SIGINT)
    return act(self, obs, rng)
offrl.policies.RandomPolicy.__call__ = interrupted"""
    code, _, err = finish(start(["--env", "hopper", "--steps", "2000", "--out", str(out)], module="offrl.collect",
                                setup=setup))
    assert code == 130
    assert last_line(err) == f"stopped: SIGINT: stopped while collecting {out}: nothing was written; run the " \
                             f"command again"
    assert list(tmp_path.iterdir()) == []


def test_sigterm_during_stage_1_is_one_line_and_leaves_no_cache_entry(tmp_path, hopper_random_file):
    setup = """
import world_model.train as wm
train_dynamics = wm.train_dynamics
def stopped(*args):
    os.kill(os.getpid(), signal.SIGTERM)
    return train_dynamics(*args)
wm.train_dynamics = stopped"""
    wm_args = [f"--world_model.{k}={v}" for k, v in TINY_WORLD_MODEL.items()]
    code, _, err = finish(start(["--dataset_path", hopper_random_file, "--env", "hopper", *wm_args,
                                 "--world_model.cache_dir", str(tmp_path / "cache")], module="world_model.train",
                                setup=setup))
    assert code == 143
    assert last_line(err) == ("stopped: SIGTERM: stopped while training the world model (stage 1): no cache entry "
                              "was written, and the next run trains it again")
    assert list((tmp_path / "cache").iterdir()) == []


def test_a_run_folder_has_one_owner_and_a_dead_owners_lock_is_taken_over(tmp_path, hopper_random_file):
    """Two runs started at once with one --run_name: the second is refused while the first holds the folder (here
    it holds it before writing anything, the moment when the old check by files let both in); after the first is
    killed (-9: no chance to release), a new run takes its stale lock over with a note (and is stopped there: what
    follows is an ordinary run)."""
    folder = tmp_path / "twin"
    setup = """
import offrl.run_dir
def held(self):  # the lock is taken: the folder is still empty
    print("READY", flush=True)
    time.sleep(120)
offrl.run_dir.RunDir.write_config = held"""
    first = start(train_args(hopper_random_file, folder), setup=setup)
    wait_ready(first)
    code, _, err = finish(start(train_args(hopper_random_file, folder)))
    assert code == 1
    assert last_line(err).startswith(f"error: {folder} is in use by another process (pid {first.pid} on ")
    first.kill()
    first.communicate(timeout=60)
    assert json.loads((folder / LOCK_FILE).read_text())["pid"] == first.pid
    owner = setup.replace('print("READY", flush=True)', 'print(open(os.path.join(self.path, "run.lock")).read())')
    code, out, err = finish(start(train_args(hopper_random_file, folder), setup=owner.replace("time.sleep(120)",
                                                                                             "sys.exit(0)")))
    assert code == 0, err
    assert f"note: {folder}: took over the lock of pid {first.pid} on " in err
    assert json.loads(out)["pid"] not in (first.pid, os.getpid())
    assert not (folder / LOCK_FILE).exists()  # released on the way out


def test_a_run_folder_made_read_only_mid_run_is_one_line_and_keeps_the_last_checkpoint(tmp_path,
                                                                                       hopper_random_file):
    folder = tmp_path / "ro"
    hook = f"    if epoch == 3:\n        os.chmod({str(folder)!r}, 0o555)"
    try:
        code, _, err = finish(start(train_args(hopper_random_file, folder), hook=hook, setup=WITHOUT_ROOT_OVERRIDE))
    finally:
        os.chmod(folder, 0o755)
    assert code == 1
    line = last_line(err)
    assert line.startswith(f"error: {folder} cannot be written any more (Permission denied writing {folder}/")
    assert f"The last good checkpoint (epoch 2) stays at {folder / 'checkpoint.msgpack'}" in line
    assert line.endswith(f"then continue with --resume {folder}")
    assert read_checkpoint(folder / "checkpoint.msgpack")["epoch"] == 2
    assert not any(path.name.endswith(".tmp") for path in folder.iterdir())


def test_stage_1_keeps_its_model_when_the_cache_entry_cannot_be_written(tmp_path, hopper_random_file, monkeypatch):
    # The cache folder disappears under the run (replaced by a file) while the model trains; training itself is
    # replaced by a model of random numbers (tests/test_wm_cache.py's), which is what is saved.
    from tests.test_wm_cache import REPORT, SPEC, model

    cache_dir = tmp_path / "cache"
    cfg = WorldModelConfig(dataset_paths=[hopper_random_file], cache_dir=str(cache_dir))
    trained = model(seed=3)

    def fit_then_lose_the_folder(*args, **kwargs):
        shutil.rmtree(cache_dir)  # with the training lock in it
        cache_dir.write_text("")
        return trained, SPEC, dict(REPORT)

    monkeypatch.setattr(wm_train, "fit", fit_then_lose_the_folder)
    with pytest.raises(cache.CacheError) as error:
        wm_train.world_model_for(TrainConfig(dataset_path=hopper_random_file, env="hopper"), cfg,
                                 log=lambda *_: None)
    message = str(error.value)
    assert message.startswith(f"world-model cache entry {cache_dir}/hopper-") and "could not be written" in message
    kept_root = Path(message.split("--world_model.cache_dir ")[1].split(",")[0])
    try:
        kept = next(kept_root.iterdir())
        assert f"the trained model is kept in {kept}:" in message
        wm, spec, report = cache.load(kept)
        assert spec == SPEC and np.array_equal(wm.state_mean, trained.state_mean) and "data_sha256" in report
        reused = wm_train.world_model_for(TrainConfig(dataset_path=hopper_random_file, env="hopper"),
                                          dataclasses.replace(cfg, cache_dir=str(kept_root)), log=lambda *_: None)
        assert reused[3] == kept
    finally:
        shutil.rmtree(kept_root)


def test_a_changed_manifest_is_named_as_the_manifest(tmp_path):
    from tests.test_wm_cache import entry

    folder = entry(tmp_path)
    path = folder / cache.MANIFEST
    held = json.loads(path.read_text())
    digit = held["sha256"]["spec.json"][0]
    held["sha256"]["spec.json"] = ("1" if digit == "0" else "0") + held["sha256"]["spec.json"][1:]  # one byte
    path.write_text(json.dumps(held, indent=2))
    with pytest.raises(cache.CacheError, match=f"{path}: checksum mismatch: the manifest was changed"):
        cache.load(folder)


# Extreme values per field type; each that a config's validation accepts must read back from config.yaml as it was.
EXTREMES = {int: [0, -1, 1, 2**63 - 1, -2**63, 10**30],
            float: [0.0, -0.0, 5e-324, 1e-320, 0.1 + 0.2, 1 / 3, 1e308, -1e308, 1.0, 3.0, float("inf"),
                    float("-inf"), float("nan")],
            str: ["", "''", '""', "yes", "no", "null", "~", "1e3", "0x10", ".inf", " padded ", "a: b", "#x",
                  "- item", "[a]", "{a: 1}", "line\nbreak", "tab\there", "q0.95", "ünï", "'quoted'", "%s"],
            bool: [True, False],
            list[str]: [[], [""], ["a,b", "yes", "rebrac.tau=0.1,0.2"]]}


def config_classes():
    return sorted({entry.config_class() for entry in registry.ALGORITHMS} | {StageOneConfig},
                  key=lambda c: c.__name__)


def leaf_fields(cls, prefix=""):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            yield from leaf_fields(hints[f.name], f"{prefix}{f.name}.")
        elif f.init and f.name != "resume":
            yield prefix + f.name, hints[f.name]


def with_field(config, dotted: str, value):
    head, _, rest = dotted.partition(".")
    if not rest:
        return dataclasses.replace(config, **{head: value})
    return dataclasses.replace(config, **{head: with_field(getattr(config, head), rest, value)})


@pytest.mark.parametrize("config_class", config_classes(), ids=lambda c: c.__name__)
def test_every_value_written_to_config_yaml_reads_back(config_class, tmp_path):
    # Each accepted value joins the first config it can share with other fields' values (cross-field checks
    # allowing), so a few files carry them all.
    accepted, batches = 0, []  # (config, the fields it changed)
    for dotted, kind in leaf_fields(config_class):
        for value in EXTREMES[kind]:
            try:
                validate_config(with_field(config_class(), dotted, value))  # a __post_init__ refuses some
            except (ConfigError, ValueError):
                continue  # refused at load: never written
            accepted += 1
            for i, (config, changed) in enumerate(batches):
                if dotted in changed:
                    continue
                try:
                    combined = with_field(config, dotted, value)
                    validate_config(combined)
                except (ConfigError, ValueError):
                    continue
                batches[i] = (combined, changed | {dotted})
                break
            else:
                batches.append((with_field(config_class(), dotted, value), {dotted}))
    assert accepted > 2 * len(list(leaf_fields(config_class)))
    assert sum(len(changed) for _, changed in batches) == accepted
    for config, _ in batches:
        RunDir(tmp_path, config, wandb=False).write_config()
        raw = read_file(str(tmp_path / "config.yaml"))
        raw.pop("resume")
        assert build_config(config_class, None, raw, {}, "config.yaml") == config


def test_an_infinite_value_is_refused_at_load():
    with pytest.raises(ConfigError, match=r"iql.beta must be a finite number .*got inf"):
        load_config(iql.IQLConfig, ("iql",), ["--iql.beta", "inf"], starts_run=False)


def test_a_duplicate_yaml_key_is_refused_naming_both_lines(tmp_path):
    path = tmp_path / "dup.yaml"
    path.write_text("num_epochs: 3\nrebrac:\n  tau: 0.1\n  actor_lr: 0.001\n  tau: 0.2\n")
    with pytest.raises(ConfigError, match=rf"{path}: duplicate key 'tau' \(first on line 3, again on line 5\)"):
        load_config(rebrac.ReBRACConfig, ("rebrac",), ["--config", str(path)], starts_run=False)


@pytest.mark.parametrize("argv, message", [
    (["--morebrac.E_t", "-1"], "morebrac.E_t = -1 would reject every candidate"),
    (["--morebrac.E_max", "-0.5"], "morebrac.E_max = -0.5 would end every rollout at its first step"),
    (["--morebrac.S_t", "-1"], "morebrac.S_t = -1 would reject every candidate: it bounds a variance"),
    (["--morebrac.E_t", "5", "--morebrac.E_max", "4"], "morebrac.E_max = 4 is below E_t = 5"),
])
def test_thresholds_that_can_never_work_are_refused_at_load(argv, message):
    with pytest.raises(ConfigError, match=message):
        load_config(morebrac.MoReBRACConfig, ("rebrac", "morebrac", "world_model"), argv, starts_run=False)


MISSING_WORLD_MODEL_DATA = ["--world_model.datasets", "[]", "--world_model.dataset_paths", "[/nonexistent.hdf5]"]


def test_what_morebrac_can_tell_before_stage_1_is_said_before_it(tmp_path, hopper_random_file, capsys):
    """Stage 1 cannot start here (its file is missing), so what comes before its error comes before stage 1."""
    base = ["--dataset_path", hopper_random_file, "--output_dir", str(tmp_path), "--wandb_mode", "disabled",
            *MISSING_WORLD_MODEL_DATA]
    with pytest.raises(DatasetError, match="world model training data"):
        morebrac.main([*base, "--morebrac.E_max", "q0.9", "--rebrac.batch_size", "5000"])
    err = capsys.readouterr().err.splitlines()
    assert re.fullmatch(r"warning: rebrac.batch_size 5000 is larger than the \d+ transitions of .*", err[0])
    assert err[1].startswith("warning: morebrac.E_max = q0.9 is a lower quantile than morebrac.E_t = q0.95")
    with pytest.raises(ConfigError, match=r"num_seeds 100000000: the training state alone would take [\d.]+ GiB "
                                          r"per device .*; at most \d+ fit one device"):
        morebrac.main([*base, "--num_seeds", "100000000"])
    assert list(tmp_path.iterdir()) == []


def test_a_seed_count_beyond_the_memory_is_refused_before_a_run_folder_exists(tmp_path, hopper_random_file):
    started = time.monotonic()
    with pytest.raises(ConfigError, match=r"num_seeds 100000000: the training state alone would take"):
        rebrac.main(train_args(hopper_random_file, tmp_path / "many", "--num_seeds", "100000000"))
    assert time.monotonic() - started < 20 and list(tmp_path.iterdir()) == []


def test_plan_refuses_counts_below_one(capsys):
    assert tables.main(["plan", "--num_seeds", "0"]) == 2
    assert capsys.readouterr().err == "error: plan --num_seeds must be at least 1, got 0\n"


def test_wandb_mode_from_the_environment_wins_over_the_config(tmp_path, monkeypatch):
    path = tmp_path / "c.yaml"
    path.write_text("wandb_mode: online\n")
    load = lambda *argv: load_config(rebrac.ReBRACConfig, ("rebrac",), list(argv), starts_run=False).wandb_mode
    monkeypatch.delenv("WANDB_MODE", raising=False)
    assert load() == "offline" and load("--config", str(path)) == "online"
    monkeypatch.setenv("WANDB_MODE", "disabled")
    assert load() == "disabled" and load("--config", str(path)) == "disabled"
    assert load("--wandb_mode", "offline") == "offline"  # the command line over the environment
    monkeypatch.setenv("WANDB_MODE", "dryrun")  # wandb's old name of offline
    assert load() == "offline"
    monkeypatch.setenv("WANDB_MODE", "sometimes")
    with pytest.raises(ConfigError, match="WANDB_MODE='sometimes' in the environment: expected online, offline"):
        load()


def test_a_one_row_file_is_not_called_empty():
    spec = env_spec("hopper")
    one = {"observations": np.zeros((1, 11)), "actions": np.zeros((1, 3))}
    with pytest.raises(DatasetError, match=r"f.hdf5: the dataset has 1 row; it needs at least two steps"):
        validate_arrays(one, spec, "f.hdf5")
    with pytest.raises(DatasetError, match=r"the dataset is empty \(0 rows\)"):
        validate_arrays({k: v[:0] for k, v in one.items()}, spec, "f.hdf5")


def test_a_sac_layout_with_wrong_shapes_is_named_as_such(tmp_path):
    shapes = {"latent_pi_0_weight": (256, 11), "latent_pi_0_bias": (256,), "latent_pi_2_weight": (256, 64),
              "latent_pi_2_bias": (256,), "mu_weight": (3, 256), "mu_bias": (3,), "log_std_weight": (3, 256),
              "log_std_bias": (3,)}
    assert set(shapes) == set(SAC_KEYS)
    path = tmp_path / "sac.npz"
    np.savez(path, **{k: np.zeros(s, np.float32) for k, s in shapes.items()})
    with pytest.raises(ValueError, match=r"sac.npz: SAC's array names, but not a SAC policy's shapes: "
                                         r"latent_pi_2_weight \(256, 64\) takes 64 inputs where latent_pi_0 gives 256"):
        load_policy(str(path), 11, 3)


def test_a_new_runs_note_goes_to_stderr(tmp_path, capsys):
    (tmp_path / "early").mkdir()
    (tmp_path / "early" / "config.yaml").write_text("{}\n")
    load_config(rebrac.ReBRACConfig, ("rebrac",), ["--output_dir", str(tmp_path), "--run_name", "early"])
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.startswith(f"note: reusing {tmp_path / 'early'}")


def test_the_shipped_configs_hold_no_key_twice():
    for config in sorted((ROOT / "configs").glob("*.yaml")):
        assert isinstance(read_file(str(config)), dict), config
