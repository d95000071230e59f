"""bench/corl_processes.py: its arithmetic on synthetic epoch logs and its argument checks (no CORL code, no
subprocesses)."""

import pytest

from tests.reference import bench_module

bench = bench_module("corl_processes")


def _log(times, evals):
    """wandb.log records as CORL's loop writes them: a training log per epoch, an evaluation log after some."""
    records = []
    for epoch, t in enumerate(times):
        records.append({"t": t, "epoch": epoch, "keys": ["ReBRAC/critic_loss", "epoch"]})
        if epoch in evals:
            records.append({"t": t + 0.5, "epoch": epoch, "keys": ["epoch", "eval/return_mean"]})
    return records


def test_timed_epochs_skip_compile_and_evaluation():
    # epoch 0 compiles (log at 100), evaluation after epochs 0, 3 and the last; epochs take 1, 2, 3, 4, 5 s
    times = [100, 101, 103, 106, 110, 115]
    intervals = bench.timed_intervals(_log(times, {0, 3, 5}), updates=10)
    assert intervals == [(101, 103, 10), (103, 106, 10), (110, 115, 10)]
    assert bench.rate(intervals) == pytest.approx(30 / 10)


def test_common_window_counts_only_what_overlaps():
    a = [(0.0, 10.0, 100), (10.0, 20.0, 100)]
    b = [(5.0, 15.0, 50), (15.0, 25.0, 50)]
    seconds, done = bench.common_window([a, b])
    assert seconds == 15.0  # 5 .. 20
    assert done == pytest.approx(50 + 100 + 50 + 25)
    assert bench.common_window([[(0.0, 1.0, 5)], [(2.0, 3.0, 5)]]) == (0.0, 0.0)


def test_an_odd_update_count_with_ours_is_refused_before_any_process_starts(monkeypatch, capsys):
    monkeypatch.setattr(bench.sys, "argv", ["corl_processes.py", "--corl_script", "absent.py", "--updates", "5",
                                            "--ours"])
    with pytest.raises(SystemExit) as stop:
        bench.main()
    assert stop.value.code == 2
    assert "--updates 5 must be a multiple of ReBRAC's policy_freq (2)" in capsys.readouterr().err
