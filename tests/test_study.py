"""experiments/study.py at toy size: real ReBRAC processes on a collected file, a sweep group paired with ReBRAC."""

import json

import numpy as np
import pytest

from experiments import study


def test_paired_difference_is_per_seed_mean_and_standard_error():
    base = {10: np.array([1.0, 2.0, 3.0]), 20: np.array([2.0, 2.0, 2.0])}
    arm = {10: np.array([2.0, 4.0, 3.0]), 30: np.array([9.0, 9.0, 9.0])}
    d = np.array([1.0, 2.0, 0.0])
    assert study.paired(arm, base) == {10: (pytest.approx(1.0), pytest.approx(d.std(ddof=1) / np.sqrt(3)), 3)}


def test_command_now_skips_finished_resumes_checkpointed_and_clears_unstarted(tmp_path):
    job = study.Job("g", ["python", "algorithms/rebrac.py", "--num_seeds", "2"], tmp_path / "g")
    assert study.command_now(job) == job.command
    job.run_dir.mkdir()
    (job.run_dir / "metrics.jsonl").write_text("{}\n")
    assert study.command_now(job) == job.command and not job.run_dir.exists()  # nothing to resume: started again
    job.run_dir.mkdir()
    (job.run_dir / "checkpoint.msgpack").write_bytes(b"x")
    assert study.command_now(job) == ["python", "algorithms/rebrac.py", "--resume", str(job.run_dir)]
    (job.run_dir / "sweep.json").write_text(json.dumps({"settings": [{"folder": "00-a"}, {"folder": "01-b"}]}))
    for folder in ("00-a", "01-b"):
        (job.run_dir / folder).mkdir()
    (job.run_dir / "00-a" / "final_scores.json").write_text("{}")
    assert study.command_now(job)[2] == "--resume"  # one setting of the sweep is not done
    (job.run_dir / "01-b" / "final_scores.json").write_text("{}")
    assert study.command_now(job) is None


def test_toy_study_pairs_sweep_members_with_rebrac_and_skips_them_when_run_again(tmp_path, hopper_random_file,
                                                                                 monkeypatch):
    monkeypatch.setitem(study.GROUPS, "bc", study.Group("rebrac", sweep=("rebrac.actor_bc_coef=0.001,0.1",)))
    data = tmp_path / "data"
    data.mkdir()
    (data / "hopper_random.hdf5").symlink_to(hopper_random_file)
    out = tmp_path / "study"
    argv = ["--data", str(data), "--out", str(out), "--preset", "toy", "--groups", "bc", "--num_seeds", "2",
            "--", "--num_epochs", "2", "--updates_per_epoch", "10", "--eval_every", "1", "--eval_episodes", "1",
            "--rebrac.num_layers", "1"]  # one hidden layer: smaller programs to compile; the pairing needs no depth
    assert study.main(argv) == 0
    report = json.loads((out / "report.json").read_text())["arms"]
    assert list(report) == ["rebrac", "bc: actor_bc_coef=0.001", "bc: actor_bc_coef=0.1"]  # baseline first
    base = study.evaluations(out / "runs" / "rebrac")
    assert sorted(base) == [10, 20] and all(len(v) == 2 for v in base.values())
    for label in ("bc: actor_bc_coef=0.001", "bc: actor_bc_coef=0.1"):
        arm = report[label]
        assert arm["finished"] and arm["updates"] == 20 and arm["of"] == 20
        scores = study.evaluations(out / arm["folder"])
        for updates in (10, 20):
            d = scores[updates] - base[updates]
            mean, se, n = arm["paired"][str(updates)]
            assert n == 2 and mean == pytest.approx(d.mean()) and se == pytest.approx(d.std(ddof=1) / np.sqrt(2))
    text = (out / "report.md").read_text()
    assert "bc: actor_bc_coef=0.1" in text and "| 20 of 20 | 2 |" in text and (out / "paired.png").exists()
    jobs = [json.loads(line) for line in (out / "jobs.jsonl").read_text().splitlines()]
    assert [(j["job"], j["exit"], j["members"]) for j in jobs] == [("rebrac", 0, 2), ("bc", 0, 4)]
    assert study.main(argv) == 0  # finished groups are not run again
    assert len((out / "jobs.jsonl").read_text().splitlines()) == 2


def test_missing_dataset_file_is_an_error_that_names_it(tmp_path, capsys):
    with pytest.raises(SystemExit):
        study.parse_args(["--data", str(tmp_path), "--out", str(tmp_path / "o"), "--groups", "kpen"])
    err = capsys.readouterr().err
    assert "hopper_random.hdf5" in err and "hopper_expert.hdf5" in err and "offrl.collect" in err


def test_a_study_stopped_by_sigterm_keeps_its_checkpoint_and_resumes_it(tmp_path, hopper_random_file):
    """SIGTERM reaches the running job through the job layer, which gives it time to checkpoint at the end of its
    epoch; run again, the study resumes that run to its end rather than starting it over."""
    import os
    import signal
    import subprocess
    import sys
    import time

    data = tmp_path / "data"
    data.mkdir()
    (data / "hopper_random.hdf5").symlink_to(hopper_random_file)
    out = tmp_path / "study"
    argv = [sys.executable, "-m", "experiments.study", "--data", str(data), "--out", str(out), "--preset", "toy",
            "--groups", "rebrac", "--num_seeds", "2", "--", "--num_epochs", "150", "--updates_per_epoch", "10",
            "--eval_every", "5", "--eval_episodes", "1", "--rebrac.num_layers", "1"]
    env = {**os.environ, "PYTHONPATH": str(study.ROOT)}
    first = subprocess.Popen(argv, env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    metrics = out / "runs" / "rebrac" / "metrics.jsonl"
    deadline = time.monotonic() + 120
    while not (metrics.exists() and '"eval/normalized_score"' in metrics.read_text()):
        assert first.poll() is None and time.monotonic() < deadline, first.communicate()[0]
        time.sleep(0.1)
    first.send_signal(signal.SIGTERM)
    first.communicate(timeout=120)
    assert first.returncode == 1
    log = (out / "logs" / "rebrac.log").read_text()
    assert "stopped: SIGTERM: checkpoint of epoch" in log and (out / "runs" / "rebrac" / "checkpoint.msgpack").exists()
    assert "stopped; run the same command again to resume" in (out / "logs" / "study.log").read_text()
    (row,) = [json.loads(line) for line in (out / "jobs.jsonl").read_text().splitlines()]
    assert row["job"] == "rebrac" and row["exit"] == 143 and not row["resumed"]
    second = subprocess.run(argv, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600, check=False)
    assert second.returncode == 0, second.stdout + second.stderr
    rows = [json.loads(line) for line in (out / "jobs.jsonl").read_text().splitlines()]
    assert [(r["job"], r["exit"], r["resumed"]) for r in rows] == [("rebrac", 143, False), ("rebrac", 0, True)]
    assert json.loads((out / "runs" / "rebrac" / "final_scores.json").read_text())["updates"] == 1500


def test_every_arm_is_evaluated_on_the_baselines_episodes(tmp_path):
    """The evaluation episodes' seed is passed to every arm: the baseline's once it has run, whatever the training
    default is when a later arm starts (a default that changed between launches would unpair them)."""
    args = study.parse_args(["--status", str(tmp_path)])
    args.eval_seed = None
    assert study.study_eval_seed(args, tmp_path) == 42
    args.eval_seed = 7
    assert study.study_eval_seed(args, tmp_path) == 7
    (tmp_path / "runs" / "rebrac").mkdir(parents=True)
    (tmp_path / "runs" / "rebrac" / "config.yaml").write_text("eval_seed: 0\nseed: 0\n")
    args.eval_seed = None
    assert study.study_eval_seed(args, tmp_path) == 0
    args.eval_seed = 7
    with pytest.raises(SystemExit, match="evaluated with eval_seed 0"):
        study.study_eval_seed(args, tmp_path)


def test_a_synthesis_draw_trains_the_model_based_groups_again_beside_draw_zero(tmp_path):
    for kind in ("random", "medium", "expert"):
        (tmp_path / f"hopper_{kind}.hdf5").touch()
    base = ["--data", str(tmp_path), "--out", str(tmp_path / "o"), "--groups", "default", "kpen"]
    args = study.parse_args([*base, "--synthesis_draw", "1"])
    jobs = {job.name: job for job in study.plan(args)}
    assert list(jobs) == ["stage1", "rebrac", "default_draw1", "kpen_draw1"]
    assert "--morebrac.synthesis_draw" not in jobs["rebrac"].command  # one ReBRAC pairs every draw
    for name in ("default_draw1", "kpen_draw1"):
        command = jobs[name].command
        assert command[command.index("--morebrac.synthesis_draw") + 1] == "1"
        assert command[command.index("--run_name") + 1] == name and jobs[name].run_dir.name == name
    assert study.members(jobs["kpen_draw1"], args) == 2 * args.num_seeds
    assert [job.name for job in study.plan(study.parse_args(base))] == ["stage1", "rebrac", "default", "kpen"]
    with pytest.raises(SystemExit):
        study.parse_args([*base, "--synthesis_draw", "-1"])
