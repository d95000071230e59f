"""Run folders you can trust: never reused, resumed as what they are, checkpoints checked, names that are names."""

import dataclasses
import json
import shutil

import jax
import numpy as np
import pytest
import yaml

import offrl.training
from algorithms import morebrac, rebrac, td3_bc
from experiments.results import dataset_row, find_runs, group_cells
from offrl.config import ConfigError
from offrl.run_dir import (
    RunDir,
    RunDirError,
    check_resumable,
    check_resume_overrides,
    load_config,
    new_run_folder,
    read_checkpoint,
)
from offrl.train_config import TrainConfig
from tests.reference import nan_after_actor_steps

TINY = ["--num_epochs", "2", "--updates_per_epoch", "4", "--eval_every", "2", "--eval_episodes", "1",
        "--num_seeds", "2", "--wandb_mode", "disabled", "--rebrac.hidden_dim", "16", "--rebrac.num_layers", "1",
        "--rebrac.batch_size", "32"]  # one hidden layer: smaller programs, compiled faster; no test here needs depth


@pytest.fixture(scope="module")
def finished(tmp_path_factory, hopper_random_file):
    """A finished 2-epoch ReBRAC run folder (copy it before changing it)."""
    out = tmp_path_factory.mktemp("runs")
    rebrac.main(["--dataset_path", hopper_random_file, "--output_dir", str(out), "--run_name", "done", *TINY])
    return out / "done"


def copy_of(folder, tmp_path, name="copy"):
    return shutil.copytree(folder, tmp_path / name)


def test_a_new_run_never_reuses_a_folder(finished, hopper_random_file):
    before = {p.name: p.read_bytes() for p in finished.iterdir() if p.is_file()}
    argv = ["--dataset_path", hopper_random_file, "--output_dir", str(finished.parent), "--run_name", "done", *TINY]
    with pytest.raises(RunDirError, match=rf"{finished} already holds a run \(rebrac\).*`--resume {finished}` "
                                          rf"continues that one"):
        rebrac.main(argv)
    assert {p.name: p.read_bytes() for p in finished.iterdir() if p.is_file()} == before  # nothing appended


def test_resume_writes_what_the_run_now_is(finished, tmp_path):
    folder = copy_of(finished, tmp_path)
    summary = rebrac.main(["--resume", str(folder), "--num_epochs", "3"])
    config = yaml.safe_load((folder / "config.yaml").read_text())
    assert config["num_epochs"] == 3 and config["resume"] == ""
    assert summary["updates"] == summary["configured_updates"] == 12
    (cell,) = group_cells(find_runs([folder])).values()
    assert cell.runs[0].updates == (12, 12)  # configured and reached agree: the table builder sees one run


def test_resume_refuses_a_schedule_shorter_than_what_was_trained(finished, tmp_path):
    folder = copy_of(finished, tmp_path)
    before = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    with pytest.raises(RunDirError, match=r"has trained 2 epochs, more than --num_epochs 1.*--num_epochs 2 or more"):
        rebrac.main(["--resume", str(folder), "--num_epochs", "1"])
    assert {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()} == before  # config.yaml kept too


def test_resume_refuses_another_config_file_and_changed_settings(finished, tmp_path):
    folder = copy_of(finished, tmp_path)
    with pytest.raises(ConfigError, match=rf"--resume {folder} continues that run with its own config.*--config "
                                          r"configs/hopper_medium.yaml cannot be combined"):
        rebrac.main(["--resume", str(folder), "--config", "configs/hopper_medium.yaml"])
    with pytest.raises(ConfigError, match=r"cannot change rebrac.hidden_dim \(the run has 16, asked 32\)"):
        rebrac.main(["--resume", str(folder), "--rebrac.hidden_dim", "32"])
    assert yaml.safe_load((folder / "config.yaml").read_text())["rebrac"]["hidden_dim"] == 16


def test_resume_may_change_what_is_not_trained_only():
    """morebrac.perturbation_batch changes memory, not the networks, so a resumed run may change it (the class's
    resume_overrides); a changed network size is still refused, and the message names what may change."""
    saved = morebrac.MoReBRACConfig()
    check_resume_overrides(saved, dataclasses.replace(saved, morebrac=dataclasses.replace(
        saved.morebrac, perturbation_batch=2)), "run")
    with pytest.raises(ConfigError, match=r"cannot change rebrac.hidden_dim .*morebrac.perturbation_batch may "
                                          r"change"):
        check_resume_overrides(saved, dataclasses.replace(saved, rebrac=rebrac.ReBRACParams(hidden_dim=32)), "run")


def test_a_run_folder_with_a_retired_field_resumes_and_the_command_line_refuses_it(finished, tmp_path):
    """rebrac.fused_critic was a field once (ReBRACConfig.retired_fields): older run folders' config.yaml still
    holds it, so resuming one drops it; asked for on the command line, it is refused with the reason."""
    folder = copy_of(finished, tmp_path)
    config = yaml.safe_load((folder / "config.yaml").read_text())
    config["rebrac"]["fused_critic"] = True
    (folder / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    assert rebrac.main(["--resume", str(folder), "--num_epochs", "3"])["updates"] == 12
    assert "fused_critic" not in yaml.safe_load((folder / "config.yaml").read_text())["rebrac"]
    with pytest.raises(ConfigError, match=r"--rebrac.fused_critic no longer exists: the fused Pallas critic "
                                          r"layers were removed.*leave it out"):
        rebrac.main(["--rebrac.fused_critic", "true", *TINY])


def corrupt(path, how):
    data = bytearray(path.read_bytes())
    if how == "truncated":
        data = data[: len(data) // 2]
    elif how == "garbage":
        data = bytearray(np.random.default_rng(0).integers(0, 256, 500, dtype=np.uint8).tobytes())
    else:  # one bit of the payload flipped
        data[len(data) * 3 // 4] ^= 0x10
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("how, message", [("truncated", "checksum mismatch"), ("bit flip", "checksum mismatch"),
                                          ("garbage", "not a checkpoint of this project's format")])
def test_a_damaged_checkpoint_is_refused_naming_the_file(finished, tmp_path, how, message):
    folder = copy_of(finished, tmp_path)
    corrupt(folder / "checkpoint.msgpack", how)
    with pytest.raises(RunDirError, match=rf"{folder / 'checkpoint.msgpack'}: {message}"):
        read_checkpoint(folder / "checkpoint.msgpack")
    with pytest.raises(RunDirError, match=rf"{folder / 'checkpoint.msgpack'}: {message}"):
        load_config(rebrac.ReBRACConfig, "rebrac", ["--resume", str(folder)])  # at load: before data and compile


def test_a_checkpoint_records_its_algorithm_and_a_checksum(finished):
    raw = (finished / "checkpoint.msgpack").read_bytes()
    assert raw.startswith(b"OFFRL-CHECKPOINT-1\n")
    payload = read_checkpoint(finished / "checkpoint.msgpack")
    assert payload["epoch"] == 2 and payload["algorithm"] == "rebrac"
    assert json.loads((finished / "run.json").read_text()) == {"algorithm": "rebrac"}


def test_resuming_with_another_algorithm_says_what_the_folder_holds(finished, tmp_path):
    folder = copy_of(finished, tmp_path)
    with pytest.raises(RunDirError, match=rf"--resume {folder}: the folder holds a rebrac run, and this script "
                                          r"trains td3_bc; resume it with algorithms/rebrac.py"):
        td3_bc.main(["--resume", str(folder)])
    (folder / "run.json").unlink()  # no algorithm recorded: nothing to resume
    with pytest.raises(RunDirError, match=r"no run.json there naming the run's algorithm, so there is no run of "
                                          r"this project to resume"):
        rebrac.main(["--resume", str(folder)])
    check_resumable(folder, "")  # a script that does not start a run (a bench) reads any run folder


def test_a_checkpoint_of_another_architecture_says_what_it_holds(finished):
    config = rebrac.ReBRACConfig(rebrac=rebrac.ReBRACParams(hidden_dim=8, num_layers=1), num_seeds=2,
                                 wandb_mode="disabled")
    algo = rebrac.make_algorithm(config, 11, 3)
    template = jax.vmap(algo.init)(jax.random.split(jax.random.PRNGKey(0), 2))
    with pytest.raises(RunDirError, match=r"holds a rebrac state that does not fit the rebrac run asked for: \d+ of "
                                          r"its arrays differ \(actor/params/.*: \(2, \d+, 16\) there, \(2, \d+, 8\) "
                                          r"here"):
        RunDir(finished, config, "rebrac").load_checkpoint(template)


def test_divergence_before_the_first_checkpoint_says_none_was_written(tmp_path, hopper_random_file, monkeypatch):
    # The poisoned epoch of tests/test_training.py's divergence test (the same program: one compile): NaN in epoch 3,
    # before the first checkpoint at epoch 4.
    monkeypatch.setattr(rebrac, "make_algorithm", nan_after_actor_steps(rebrac.make_algorithm, 4))
    with pytest.raises(offrl.training.TrainingDiverged) as error:
        rebrac.main(["--dataset_path", hopper_random_file, "--output_dir", str(tmp_path), "--run_name", "nan", *TINY,
                     "--num_epochs", "4", "--eval_every", "4"])
    message = str(error.value)
    assert "critic_loss became NaN or inf in epoch 3" in message
    assert "No checkpoint was written before it (the first comes with the evaluation at epoch 4)" in message
    assert "stays at" not in message and not (tmp_path / "nan" / "checkpoint.msgpack").exists()
    assert f"{tmp_path / 'nan'} keeps the metrics so far" in message  # epochs 1 and 2
    config = TrainConfig(output_dir=str(tmp_path), run_name="early", wandb_mode="disabled", eval_every=4)
    early = RunDir.create(config, "rebrac")  # as a run that diverges in its first epoch leaves its folder
    assert offrl.training.kept_checkpoint(early, config).endswith(f"{early.path} holds no metrics, and a new run "
                                                                  f"may reuse it.")
    assert new_run_folder(config, "rebrac") == early.path
    with pytest.raises(RunDirError, match="already holds a run"):
        new_run_folder(dataclasses.replace(config, run_name="nan"), "rebrac")


def test_a_run_refused_before_training_leaves_no_folder_and_an_unwritable_output_dir_is_refused_at_load(
        tmp_path, hopper_random_file):
    argv = ["--dataset_path", hopper_random_file, "--output_dir", str(tmp_path), "--run_name", "three", *TINY]
    with pytest.raises(ValueError, match="num_devices"):
        rebrac.main([*argv, "--num_devices", "3"])  # this machine has fewer devices, or 2 seeds do not split
    assert not (tmp_path / "three").exists()
    (tmp_path / "file").write_text("")
    for bad in (tmp_path / "file", tmp_path / "file" / "runs"):
        with pytest.raises(RunDirError, match=rf"output_dir {bad} cannot be written \({tmp_path / 'file'} is a "
                                              rf"file, not a folder\); pass a writable --output_dir"):
            load_config(rebrac.ReBRACConfig, "rebrac", ["--output_dir", str(bad)])


def test_a_minari_run_is_named_after_its_dataset_id(tmp_path):
    config = TrainConfig(dataset="minari:probe/hopper-random-v0", output_dir=str(tmp_path), wandb_mode="disabled")
    run = RunDir.create(config, "rebrac")
    assert run.path.parent == tmp_path and run.path.name.startswith("rebrac-probe_hopper-random-v0-seed0-")
    run.write_final_scores({"normalized_score": np.array([1.0]), "return": np.array([10.0])}, 1, 1000)
    assert dataset_row(yaml.safe_load((run.path / "config.yaml").read_text()))[0] == "probe_hopper-random-v0"
    # Two default names in the same second do not share a folder.
    assert RunDir.create(config, "rebrac").path != run.path
    assert dataset_row({"dataset": "", "dataset_path": "/data/my file.hdf5"})[0] == "my_file"
