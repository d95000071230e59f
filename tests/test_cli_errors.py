"""Expected errors (config, dataset, run folder) print one line to stderr and exit non-zero, without a traceback;
OFFRL_DEBUG=1 keeps the traceback. Every script's `__main__` goes through offrl.cli.run_main."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from algorithms import rebrac
from offrl.cli import run_main
from offrl.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ["algorithms/rebrac.py", "algorithms/td3_bc.py", "algorithms/iql.py", "algorithms/sac_rnd.py",
           "algorithms/morebrac.py", "algorithms/more.py", "world_model/train.py", "offrl/collect.py"]


def run(*args, debug=False):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    env.pop("OFFRL_DEBUG", None)
    if debug:
        env["OFFRL_DEBUG"] = "1"
    return subprocess.run([sys.executable, *args], check=False, cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_script_runs_its_main_through_run_main(script):
    source = (ROOT / script).read_text()
    assert 'if __name__ == "__main__":\n    run_main(main)\n' in source


def one_line(proc):
    lines = proc.stderr.strip().splitlines()
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(lines) == 1, proc.stderr
    return lines[0]


def test_a_config_error_is_one_line_and_exit_2():
    proc = run("algorithms/rebrac.py", "--num_seeds", "1.5")
    assert proc.returncode == 2
    assert one_line(proc) == "error: num_seeds: expected an integer, got '1.5' (command line)"


def test_a_dataset_error_is_one_line_and_exit_1(tmp_path):
    missing = tmp_path / "none.hdf5"
    proc = run("-m", "world_model.train", "--dataset_path", str(missing), "--env", "hopper")
    assert proc.returncode == 1
    line = one_line(proc)
    assert line.startswith("error: world model training data") and str(missing) in line


def test_collect_errors_are_one_line():
    proc = run("-m", "offrl.collect", "--env", "ant", "--steps", "10", "--out", "/tmp/never.hdf5")
    assert proc.returncode == 2 and one_line(proc).startswith("error: --env: unknown environment 'ant'")


def test_the_traceback_is_kept_behind_offrl_debug(monkeypatch, capsys):
    monkeypatch.delenv("OFFRL_DEBUG", raising=False)
    with pytest.raises(SystemExit) as exit_info:
        run_main(rebrac.main, ["--rebrac.gamma", "2"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == "error: rebrac.gamma must be in (0, 1], got 2.0\n"
    monkeypatch.setenv("OFFRL_DEBUG", "1")
    with pytest.raises(ConfigError, match="rebrac.gamma"):
        run_main(rebrac.main, ["--rebrac.gamma", "2"])


def test_unexpected_errors_keep_their_traceback():
    def broken(argv):
        raise KeyError("a bug")

    with pytest.raises(KeyError):
        run_main(broken, [])
