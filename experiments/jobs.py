"""The one job layer of the lab: a command runs as a local process or as a SLURM job through submitit.

`run_jobs` starts each job once the jobs it needs have ended well, at most `parallel` at a time, prints a line per
start and end and a summary every few minutes, and stops what it started when it is stopped (Ctrl-C, SIGTERM under
`sigterm_as_exit`, an error). `experiments.tables plan --run` (runner.py) and `dataset_comparison.py` both use it.

A job's command is computed when the job starts, where it runs: a training run that holds a checkpoint then
continues with `--resume`, so a SLURM job that is requeued (preempted, near its time limit, `scontrol requeue`)
continues where its last checkpoint left it. Each job's output is appended to its log (beside its run folder);
under SLURM, submitit's own files (the pickled job, its stdout and stderr) are in `<log without .log>.submitit/`.
"""

from __future__ import annotations

import contextlib
import functools
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
# SLURM sends SIGTERM to every process of a job it cancels, requeues or preempts, and SIGKILL KillWait seconds
# later (30 by default); a job whose child training process died of that SIGTERM waits this long for the kill
# rather than reporting a failure that would end the job before its requeued copy runs.
STOPPING_WAIT_S = 300
# How long the training process gets to write its checkpoint at the end of its epoch and exit after submitit's
# signal before the time limit (SIGUSR2, `signal_delay_s` before it), before the job is requeued anyway (the
# requeue's SIGTERM then stops it at once, and its previous checkpoint stands).
CHECKPOINT_WAIT_S = 60


class NotStarted(Exception):
    """A job that cannot start (the message says why), raised by its command."""


@dataclass
class Job:
    name: str
    command: Callable[[], list[str] | None]  # picklable; None: nothing to do (finished); NotStarted: cannot start
    log: Path  # the job's output, appended
    needs: tuple[str, ...] = ()  # jobs that must end with exit status 0 (or have had nothing to do) first
    env: dict[str, str] = field(default_factory=dict)  # set in the job's environment on top of this process's
    log_command: bool = False  # write `$ command` to the log before the output
    gpu: bool = True  # under SLURM: ask for the settings' GPUs (a collection needs none)

    @property
    def slurm_folder(self) -> Path:
        return self.log.with_suffix(".submitit")


def shown(command: list[str]) -> str:
    """A command as the logs record it, `python` and repository-relative paths, the same on every machine."""
    words = ["python" if word == sys.executable else word.replace(f"{REPO}{os.sep}", "") for word in command]
    return shlex.join(words)


def job_environment(job: Job) -> dict[str, str]:
    path = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    return {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": path, **job.env}


# local processes
class LocalExecutor:
    """Each job a child process of this one, in its own process group (stopping it stops its children too).
    `to_terminal`: the output goes to this process's stdout instead of the job's log."""

    name = "local"
    poll_interval_s = 0.2

    def __init__(self, to_terminal: bool = False, stop_wait_s: float = 30.0):
        # a stopped training process checkpoints at the end of its epoch: how long it gets before SIGKILL
        self.to_terminal, self.stop_wait_s = to_terminal, stop_wait_s

    def start(self, job: Job):
        argv = job.command()
        if argv is None:
            return None
        if self.to_terminal:
            return subprocess.Popen(argv, cwd=REPO, env=job_environment(job), process_group=0)
        job.log.parent.mkdir(parents=True, exist_ok=True)
        with open(job.log, "ab" if job.log_command else "wb") as log:  # the child keeps its own descriptor
            if job.log_command:
                log.write(f"$ {shown(argv)}\n".encode())
                log.flush()
            return subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, cwd=REPO, env=job_environment(job),
                                    process_group=0)

    def poll(self, process) -> int | None:
        return process.poll()

    def describe(self, process) -> str:
        return f"pid {process.pid}"

    def stop(self, processes: list) -> None:
        for process in processes:
            if process.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(process.pid, signal.SIGTERM)
        for process in processes:
            try:
                process.wait(timeout=self.stop_wait_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(process.pid, signal.SIGKILL)
                process.wait()


# SLURM through submitit
@dataclass
class SlurmSettings:
    """What each job asks SLURM for; the keys of `--slurm_config FILE.yaml` are these names."""

    partition: str | None = None
    account: str | None = None
    qos: str | None = None
    time_minutes: int = 240  # each job's time limit; a job near it checkpoints and requeues itself
    gpus: int = 1  # as --gres gpu:N (0: no --gres)
    cpus: int = 8  # --cpus-per-task: evaluation episodes and data loading run on them
    mem_gb: float | None = None
    array_parallelism: int = 256  # at most this many of the plan's jobs queued or running at once
    signal_delay_s: int = 120  # submitit's SIGUSR2 comes this long before the time limit
    max_requeues_at_time_limit: int = 10  # then a job that keeps reaching its limit fails (preemptions: no limit)
    constraint: str | None = None
    setup: list[str] = field(default_factory=list)  # shell lines run in each job first (module load, activate)

    @classmethod
    def load(cls, path: str | None, overrides: dict) -> SlurmSettings:
        """The YAML file's settings (if any), then the flags given (`overrides`, None: not given)."""
        values = {}
        if path:
            if not Path(path).is_file():
                raise ValueError(f"no SLURM settings file {path}")
            values = yaml.safe_load(Path(path).read_text()) or {}
            if not isinstance(values, dict):
                raise ValueError(f"{path} must be a mapping of SLURM settings")
            known = {f.name for f in fields(cls)}
            unknown = sorted(set(values) - known)
            if unknown:
                raise ValueError(f"{path}: unknown SLURM settings {', '.join(unknown)} "
                                 f"(known: {', '.join(sorted(known))})")
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)

    def submitit_parameters(self, name: str, gpu: bool = True) -> dict:
        parameters = {"name": name, "timeout_min": int(self.time_minutes), "cpus_per_task": int(self.cpus),
                      "slurm_signal_delay_s": int(self.signal_delay_s), "tasks_per_node": 1, "nodes": 1,
                      "slurm_setup": list(self.setup)}
        optional = {"slurm_partition": self.partition, "slurm_account": self.account, "slurm_qos": self.qos,
                    "slurm_constraint": self.constraint, "mem_gb": self.mem_gb,
                    "slurm_gres": f"gpu:{self.gpus}" if self.gpus and gpu else None}
        return {**parameters, **{k: v for k, v in optional.items() if v is not None}}


class InSlurmJob:
    """What a SLURM job runs (submitit pickles it and calls it on the node): the job's command as a child process
    whose output goes to the job's log.

    SLURM's signals reach every process of the job, the child too, which stops at a stop signal (training: after
    a checkpoint at the end of its epoch). SIGTERM (a cancel, a requeue, a preemption): this process waits for
    SLURM's kill instead of ending the job, so that a requeued job runs again and its command continues the run
    with `--resume`. SIGUSR2 (submitit's, before the time limit) calls `checkpoint`, which waits for the child to
    end, then submitit requeues this job."""

    def __init__(self, job: Job):
        self.job = job
        self._child = None
        self._stopping = False

    def __getstate__(self):
        return {"job": self.job}

    def __setstate__(self, state):
        self.__init__(state["job"])

    def __call__(self) -> int:
        signal.signal(signal.SIGTERM, self._on_sigterm)  # replaces submitit's, which only logs it
        argv = self.job.command()
        if argv is None:
            return 0
        with open(self.job.log, "ab") as log:
            log.write(f"# SLURM job {os.environ.get('SLURM_JOB_ID', '?')} on {os.uname().nodename}, start "
                      f"{int(os.environ.get('SLURM_RESTART_COUNT', '0')) + 1}: $ {shown(argv)}\n".encode())
            log.flush()
            # in this process's group: SLURM's signals reach the child as they reach this process
            self._child = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, cwd=REPO,
                                           env=job_environment(self.job))
        while self._child.poll() is None:
            time.sleep(0.5)
        if self._stopping:
            time.sleep(STOPPING_WAIT_S)
            raise RuntimeError(f"stopped by SIGTERM and not killed within {STOPPING_WAIT_S} s")
        return self._child.returncode

    def _on_sigterm(self, signum, frame):
        self._stopping = True

    def checkpoint(self, *args, **kwargs):
        """submitit's SIGUSR2 has reached the child too, a stop signal of every script (offrl/stopping.py): training
        writes a checkpoint at the end of its epoch and exits. This waits for that (a second signal would stop it
        at once, keeping the previous checkpoint), then submitit requeues the job."""
        import submitit

        self._stopping = True
        if self._child is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._child.wait(timeout=CHECKPOINT_WAIT_S)
        return submitit.helpers.DelayedSubmission(InSlurmJob(self.job))


@functools.cache
def _accounting() -> bool:
    """Whether sacct answers here (a cluster without slurmdbd has no accounting: submitit's states are then
    unknown, and squeue's are used)."""
    try:
        return subprocess.run(["sacct", "-n", "-X", "-j", "1"], capture_output=True, timeout=60,
                              check=False).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def slurm_state(job) -> str:
    """The scheduler's state of a submitit job: sacct's through submitit, else squeue's, else GONE (neither
    knows it: it ended long ago or never ran)."""
    if _accounting():
        state = job.watcher.get_state(job.job_id, mode="force")
        if state != "UNKNOWN":
            return state
    try:  # every state (by default squeue leaves out some, such as a requeued job's REQUEUED)
        asked = subprocess.run(["squeue", "-h", "-t", "all", "-j", str(job.job_id), "-o", "%T"], capture_output=True,
                               text=True, timeout=60, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return "UNKNOWN"
    if asked.returncode:  # the controller busy or unreachable, or a job it no longer knows
        return "GONE" if "Invalid job id" in asked.stderr else "UNKNOWN"
    out = asked.stdout.strip()
    return out.splitlines()[0] if out else "GONE"


ENDED = ("COMPLETED", "FAILED", "CANCELLED", "TIMEOUT", "OUT_OF_MEMORY", "NODE_FAIL", "BOOT_FAIL", "DEADLINE",
         "PREEMPTED", "GONE")


class SlurmExecutor:
    """Each job a SLURM job submitted through submitit, its files in the job's `.submitit` folder."""

    name = "slurm"
    poll_interval_s = 2.0
    state_interval_s = 15.0  # how often a job without a result is asked about (its result file is checked always)

    ended_grace_s = 60.0

    def __init__(self, settings: SlurmSettings):
        self.settings = settings
        self._asked, self._ended = {}, {}

    def start(self, job: Job):
        """Submit the job, or take up its last SLURM job when that one is still queued or running (submitted by an
        earlier run of the command that was stopped without cancelling it): never two jobs on one run folder."""
        import submitit

        job.log.parent.mkdir(parents=True, exist_ok=True)
        last = last_slurm_job(job)
        if last is not None and not last.paths.result_pickle.exists() and slurm_state(last).split()[0] not in (
                *ENDED, "UNKNOWN"):
            return last
        executor = submitit.AutoExecutor(folder=job.slurm_folder, cluster="slurm",
                                         slurm_max_num_timeout=self.settings.max_requeues_at_time_limit)
        executor.update_parameters(**self.settings.submitit_parameters(job.name, job.gpu))
        return executor.submit(InSlurmJob(job))

    def poll(self, submitted) -> int | None:
        if submitted.paths.result_pickle.exists():
            return self._outcome(submitted)
        now = time.monotonic()
        if now - self._asked.get(submitted.job_id, 0.0) < self.state_interval_s:
            return None
        self._asked[submitted.job_id] = now
        state = slurm_state(submitted).split()[0]
        if state not in ENDED:
            self._ended.pop(submitted.job_id, None)
            return None
        # ended without a result: failed, unless the result appears or the job comes back within a grace period
        # (a requeue passes through states that end a job, and the result file may lag on a shared file system)
        first = self._ended.setdefault(submitted.job_id, now)
        if now - first < self.ended_grace_s or submitted.paths.result_pickle.exists():
            return None
        print(f"SLURM job {submitted.job_id}: {state} without a result; see {submitted.paths.stderr}",
              file=sys.stderr, flush=True)
        return 1

    @staticmethod
    def _outcome(submitted) -> int:
        from submitit.core.utils import FailedJobError, UncompletedJobError

        try:
            return int(submitted.result())
        except (FailedJobError, UncompletedJobError) as error:  # the job raised: submitit carries its traceback
            lines = [line for line in str(error).splitlines() if line.strip()]
            print(f"SLURM job {submitted.job_id} failed: {lines[-1] if lines else error}", file=sys.stderr,
                  flush=True)
            return 1

    def describe(self, submitted) -> str:
        return f"SLURM job {submitted.job_id}"

    def stop(self, submitted: list) -> None:
        for job in submitted:
            if not job.paths.result_pickle.exists():
                job.cancel(check=False)


def last_slurm_job(job: Job):
    """The submitit handle of the last SLURM job submitted for `job` (from its .submitit folder), or None."""
    import submitit

    ids = [p.name.removesuffix("_submitted.pkl") for p in job.slurm_folder.glob("*_submitted.pkl")]
    if not ids:
        return None
    last = max(ids, key=lambda i: (int(i) if i.isdigit() else -1, i))
    return submitit.SlurmJob(folder=job.slurm_folder, job_id=last)


def slurm_status(jobs: list[Job]) -> list[tuple[str, str, str]]:
    """(job name, SLURM job id, state) of the last SLURM job submitted for each of `jobs` that has one."""
    rows = []
    for job in jobs:
        handle = last_slurm_job(job)
        if handle is not None:
            state = "COMPLETED (result written)" if handle.paths.result_pickle.exists() else slurm_state(handle)
            rows.append((job.name, handle.job_id, state))
    return rows


SLURM_FLAGS = {  # flag (--slurm_<name>): its type and help
    "partition": (str, "the partition"), "account": (str, "the account"), "qos": (str, "the quality of service"),
    "time_minutes": (int, "each job's time limit"), "gpus": (int, "GPUs per job, as --gres gpu:N"),
    "cpus": (int, "CPUs per job"), "mem_gb": (float, "memory per job"),
    "array_parallelism": (int, "at most this many jobs queued or running at once"),
    "signal_delay_s": (int, "seconds before the time limit that a job checkpoints and requeues itself"),
    "constraint": (str, "a node feature constraint"),
}


def add_executor_arguments(parser, logs: str) -> None:
    """--executor and the SLURM settings, for every command line that runs jobs."""
    parser.add_argument("--executor", choices=("local", "slurm"), default="local",
                        help=f"local processes, or one SLURM job each through submitit (logs: {logs}; a job that "
                             f"is preempted or reaches its time limit requeues itself and resumes its run)")
    group = parser.add_argument_group("SLURM (--executor slurm): these flags, or their names as keys of a YAML file")
    group.add_argument("--slurm_config", help="a YAML file of the settings below (the flags given win)")
    defaults = SlurmSettings()
    for name, (kind, help_) in SLURM_FLAGS.items():
        default = getattr(defaults, name)
        group.add_argument(f"--slurm_{name}", type=kind,
                           help=help_ + (f" (default {default})" if default is not None else ""))


def slurm_settings(args) -> SlurmSettings:
    """--slurm_config's file, then the --slurm_* flags given; ValueError names what is wrong."""
    try:
        return SlurmSettings.load(args.slurm_config, {k: getattr(args, f"slurm_{k}") for k in SLURM_FLAGS})
    except TypeError as error:
        raise ValueError(f"SLURM settings: {error}") from None


# the scheduler
@dataclass
class JobState:
    job: Job
    state: str = "waiting"  # waiting | running | done | failed | skipped
    started: float = 0.0
    ended: float = 0.0
    handle: object = None
    returncode: int | None = None


def run_jobs(jobs: list[Job], executor, parallel: int, say: Callable[[str], None] = print,
             summary_every_s: float = 300.0, on_tick: Callable[[dict[str, JobState]], None] | None = None
             ) -> dict[str, JobState]:
    """Run `jobs` (in this order where their needs allow), at most `parallel` at once; their end states."""
    states = {job.name: JobState(job) for job in jobs}
    total, begun = len(jobs), time.monotonic()
    last_summary = begun
    count = 0
    try:
        while any(s.state in ("waiting", "running") for s in states.values()):
            for s in states.values():
                if s.state == "running":
                    code = executor.poll(s.handle)
                    if code is not None:
                        s.state, s.returncode, s.ended = ("done" if code == 0 else "failed"), code, time.monotonic()
                        say(f"{s.job.name} {'finished' if code == 0 else 'failed'} (exit {code}) after "
                            f"{_minutes(s.ended - s.started)}")
            running = sum(s.state == "running" for s in states.values())
            for s in states.values():
                if s.state != "waiting" or running >= parallel:
                    continue
                needs = [states[n].state for n in s.job.needs if n in states]
                if "failed" in needs:
                    s.state = "failed"
                    say(f"{s.job.name} not started: a job it needs failed")
                elif all(n in ("done", "skipped") for n in needs):
                    count += 1
                    s.started = time.monotonic()
                    try:
                        s.handle = executor.start(s.job)
                    except NotStarted as why:
                        s.state, s.ended = "failed", s.started
                        say(f"{s.job.name} not started: {why}")
                        continue
                    if s.handle is None:
                        s.state, s.ended = "skipped", s.started
                        say(f"[{count}/{total}] {s.job.name}: nothing to do")
                        continue
                    s.state = "running"
                    running += 1
                    where = "" if getattr(executor, "to_terminal", False) else f", log {s.job.log}"
                    say(f"[{count}/{total}] {s.job.name} started ({executor.describe(s.handle)}){where}")
            if on_tick:
                on_tick(states)
            if time.monotonic() - last_summary >= summary_every_s:
                last_summary = time.monotonic()
                say(summary(states, last_summary - begun))
            time.sleep(executor.poll_interval_s)
    finally:  # stopped early: stop what still runs (SLURM: cancel it); the next run resumes it
        still = [s for s in states.values() if s.state == "running"]
        if still:
            executor.stop([s.handle for s in still])
            for s in still:
                print(f"{s.job.name} stopped", file=sys.stderr, flush=True)
    return states


def summary(states: dict[str, JobState], elapsed_s: float) -> str:
    """'after 12.0 min: 2 running (a 3.1 min, b 1.0 min), 3 waiting, 4 done'."""
    now = time.monotonic()
    parts = []
    for kind in ("running", "waiting", "done", "skipped", "failed"):
        these = [s for s in states.values() if s.state == kind]
        if these:
            running = ", ".join(f"{s.job.name} {_minutes(now - s.started)}" for s in these)
            parts.append(f"{len(these)} {kind}" + (f" ({running})" if kind == "running" else ""))
    return f"after {_minutes(elapsed_s)}: {', '.join(parts)}"


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.1f} min"


@contextlib.contextmanager
def sigterm_as_exit():
    """SIGTERM raises SystemExit here, so the jobs started are stopped rather than left as orphans holding the
    GPU; the next run resumes them. (Signal handlers can only be set from the main thread.)"""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
