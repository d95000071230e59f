"""The job layer on a real one-node SLURM cluster (Debian's slurm-wlm and munge, started by .ci/slurm_cluster.sh):
`plan --run --executor slurm` runs a tiny plan through submitit, its job is requeued mid-run by `scontrol requeue`
and by submitit's time-limit signal (SIGUSR2), and the requeued job resumes to the same final_scores.json as an
uninterrupted local run."""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CLUSTER = REPO / ".ci" / "slurm_cluster.sh"
TINY = ["--eval_every", "5", "--eval_episodes", "2", "--wandb_mode", "disabled", "--rebrac.hidden_dim", "16",
        "--rebrac.num_layers", "1", "--rebrac.batch_size", "32"]


@pytest.fixture(scope="module")
def slurm_env(tmp_path_factory):
    """The environment of a client of a one-node cluster started here, and stopped after the module."""
    missing = [name for name in ("slurmctld", "slurmd", "munged", "sbatch") if not shutil.which(name)]
    if missing:
        pytest.skip(f"no {', '.join(missing)}: slurm-wlm and munge are not installed (as root, "
                    f".ci/slurm_cluster.sh install installs them; CI does)")
    if os.geteuid() != 0:
        pytest.skip("the test cluster's daemons run as root (SlurmUser=root); run as root, as CI does")
    if subprocess.run(["pgrep", "-x", "slurmctld"], capture_output=True, check=False).returncode == 0:
        pytest.skip("a slurmctld already runs on this machine; the test cluster would take its ports")
    folder = Path(tmp_path_factory.mktemp("slurm"))
    started = subprocess.run([str(CLUSTER), "start", str(folder)], capture_output=True, text=True, timeout=60,
                             check=False)
    try:
        assert started.returncode == 0, started.stderr
        yield {**os.environ, "SLURM_CONF": str(folder / "slurm.conf"),
               "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    finally:
        subprocess.run([str(CLUSTER), "stop", str(folder)], timeout=60, check=False)


def plan(config: Path, out: Path, *flags: str) -> list[str]:
    return [sys.executable, "-m", "experiments.tables", "plan", "--algorithms", "rebrac", "--datasets", str(config),
            "--num_seeds", "2", "--num_epochs", "80", "--updates_per_epoch", "4", "--output_dir", str(out), *flags,
            "--", *TINY]


def squeue_state(job_id: str, env: dict) -> str:
    return subprocess.run(["squeue", "-h", "-t", "all", "-j", job_id, "-o", "%T"], env=env, capture_output=True,
                          text=True, timeout=30, check=False).stdout.strip()


def release_when_requeued(job_id: str, env: dict, deadline: float) -> None:
    """SLURM holds a requeued job for two minutes before it may start again; the test releases it as soon as the
    node is idle and a second has passed. slurmd revokes the job's credential when the job is requeued, with
    timestamps of one second: a copy of the job started in the same second gets a credential that counts as
    revoked, and SLURM kills it at launch ("Job credential revoked"), ending the job."""
    while squeue_state(job_id, env) != "PENDING" or subprocess.run(
            ["sinfo", "-h", "-o", "%T"], env=env, capture_output=True, text=True, timeout=30,
            check=False).stdout.strip() != "idle":
        assert time.monotonic() < deadline, f"job {job_id} was not requeued, or its node did not become idle"
        time.sleep(0.2)
    time.sleep(2.0)
    subprocess.run(["scontrol", "update", f"JobId={job_id}", "StartTime=now"], env=env, timeout=30, check=True)


def test_a_requeued_slurm_job_resumes_to_the_result_of_an_uninterrupted_run(slurm_env, tmp_path, hopper_random_file):
    """Interrupted twice: by `scontrol requeue` (as a preemption: SIGTERM to the job, which waits for SLURM's kill
    and requeue), then by submitit's signal before a time limit (SIGUSR2: the job waits for its run to checkpoint,
    and requeues itself); each time the run checkpoints at the end of its epoch and the requeued job resumes it."""
    config = tmp_path / "tiny.yaml"
    config.write_text(f"dataset_path: {hopper_random_file}\nenv: hopper\n")
    name = "rebrac-hopper_random"
    # the uninterrupted run first: the SLURM run then finds its programs in the tests' compilation cache
    local = subprocess.run(plan(config, tmp_path / "local", "--run"), env=slurm_env, cwd=tmp_path,
                           capture_output=True, text=True, timeout=240, check=False)
    assert local.returncode == 0, local.stdout + local.stderr
    on_slurm = subprocess.Popen(plan(config, tmp_path / "slurm", "--run", "--executor", "slurm", "--slurm_gpus", "0",
                                     "--slurm_cpus", "1", "--slurm_time_minutes", "10"),
                                env=slurm_env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True)
    run, submitit_folder = tmp_path / "slurm" / name, tmp_path / "slurm" / f"{name}.submitit"
    log = tmp_path / "slurm" / f"{name}.log"
    try:
        deadline = time.monotonic() + 240  # about 60 s here; the margin is for a machine busy with other tests
        for start, interrupt in ((1, ["scontrol", "requeue"]), (2, ["scancel", "--signal", "USR2"])):
            wait_for(lambda start=start: log.exists() and f", start {start}: " in log.read_text(), on_slurm, deadline)
            before = len(evaluations(run))
            # mid-run: this start of the job has evaluated (and checkpointed), the run has not ended
            wait_for(lambda before=before: len(evaluations(run)) > before, on_slurm, deadline)
            assert not (run / "final_scores.json").exists(), f"the run ended before interruption {start}"
            (job_id,) = [p.name.removesuffix("_submitted.pkl") for p in submitit_folder.glob("*_submitted.pkl")]
            subprocess.run([*interrupt, job_id], env=slurm_env, timeout=30, check=True)
            release_when_requeued(job_id, slurm_env, deadline)
        out, _ = on_slurm.communicate(timeout=max(10.0, deadline - time.monotonic()))
        assert on_slurm.returncode == 0, out
    finally:
        if on_slurm.poll() is None:
            on_slurm.kill()
    text = log.read_text()
    assert f"SLURM job {job_id} on" in text
    assert ", start 2: $ python algorithms/rebrac.py --resume" in text and ", start 3: $ python" in text
    # both signals reached the training process, which checkpointed at the end of its epoch each time
    assert "stopped: SIGTERM: checkpoint of epoch" in text and "stopped: SIGUSR2: checkpoint of epoch" in text
    resumed = json.loads((run / "final_scores.json").read_text())
    uninterrupted = json.loads((tmp_path / "local" / name / "final_scores.json").read_text())
    assert resumed["updates"] == 320 and resumed == uninterrupted
    status = subprocess.run(plan(config, tmp_path / "slurm", "--status"), env=slurm_env, cwd=tmp_path,
                            capture_output=True, text=True, timeout=60, check=True).stdout
    assert status.splitlines()[-1].startswith(f"{name}: finished; SLURM job {job_id} ")


def evaluations(run: Path) -> list[int]:
    path = run / "metrics.jsonl"
    lines = path.read_text().splitlines() if path.exists() else []
    return [line for line in lines if '"eval/normalized_score"' in line]


def wait_for(condition, process: subprocess.Popen, deadline: float) -> None:
    while not condition():
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()[0]
        time.sleep(0.05)
