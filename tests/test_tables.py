"""Tables and curves from run folders written by RunDir exactly as training writes them (offrl/training.py)."""

import csv
import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import yaml

from algorithms.morebrac import MoReBRACConfig, MoReBRACParams
from algorithms.rebrac import ReBRACConfig
from experiments import registry
from experiments.results import TableError, find_runs, group_cells
from experiments.runner import PlannedRun, plan_runs
from experiments.tables import ablation_table, main, main_table, plot_curves
from offrl.run_dir import RunDir
from offrl.train_config import TrainConfig


def _other_config(section: str):
    """A config class shaped like the other algorithms' (shared fields plus one section of their own)."""
    params = dataclasses.make_dataclass(f"{section}_params", [("alpha", float, 2.5)])
    return dataclasses.make_dataclass(f"{section}_config",
                                      [(section, params, dataclasses.field(default_factory=params))],
                                      bases=(TrainConfig,))


CONFIGS = {"rebrac": ReBRACConfig, "morebrac": MoReBRACConfig, "td3_bc": _other_config("td3_bc"),
           "iql": _other_config("iql")}


def write_run(root, name, algorithm, scores, dataset="hopper-medium-v2", dataset_path="", seed=0, num_epochs=4,
              updates_per_epoch=100, eval_every=2, final_updates=None, flags_off=(), stopped_at_time_limit=False,
              **fields):
    """A finished run folder: config.yaml, metrics.jsonl and final_scores.json written through RunDir the way
    `offrl.training.train` writes them; the evaluations ramp linearly up to the final per-seed `scores`."""
    config = CONFIGS[algorithm](dataset=dataset, dataset_path=dataset_path, seed=seed, num_seeds=len(scores),
                                num_epochs=num_epochs, updates_per_epoch=updates_per_epoch, eval_every=eval_every,
                                output_dir=str(root), run_name=name, wandb_mode="disabled", **fields)
    if flags_off:
        config.morebrac = dataclasses.replace(config.morebrac, **{flag: False for flag in flags_off})
    run = RunDir.create(config, algorithm)
    scores = np.asarray(scores, np.float64)
    for epoch in range(1, num_epochs + 1):
        updates = epoch * updates_per_epoch
        run.log({"epoch": epoch, "updates": updates, "updates_per_second": 100.0,
                 "critic_loss": np.ones(len(scores), np.float32)})
        if epoch % eval_every == 0 or epoch == num_epochs:
            now = scores * epoch / num_epochs
            run.log({"epoch": epoch, "updates": updates, "eval/return": 30 * now, "eval/normalized_score": now})
    final_updates = final_updates or num_epochs * updates_per_epoch
    run.write_final_scores({"return": 30 * scores, "normalized_score": scores}, final_updates // updates_per_epoch,
                           final_updates, stopped_at_time_limit)
    return run.path


@pytest.fixture
def paper_runs(tmp_path):
    """Three datasets of two types, four algorithms; MoReBRAC lacks hopper-random; ReBRAC's seeds are split."""
    root = tmp_path / "runs"
    cells = {
        "hopper-medium-v2": {"td3_bc": [50, 60], "iql": [70, 70], "rebrac": [100, 102], "morebrac": [99, 101]},
        "walker2d-medium-v2": {"td3_bc": [80], "iql": [80], "rebrac": [90], "morebrac": [95]},
        "hopper-random-v2": {"td3_bc": [10], "iql": [10], "rebrac": [5]},
    }
    for dataset, by_alg in cells.items():
        for alg, scores in by_alg.items():
            if alg == "rebrac" and dataset == "hopper-medium-v2":  # seeds 0 and 1 in two runs of one cell
                write_run(root, f"{alg}-{dataset}-a", alg, scores[:1], dataset, seed=0)
                write_run(root, f"{alg}-{dataset}-b", alg, scores[1:], dataset, seed=1)
            else:
                write_run(root, f"{alg}-{dataset}", alg, scores, dataset)
    write_run(root, "morebrac-no_vae-hopper-medium-v2", "morebrac", [50, 50], flags_off=["use_vae"])
    return root


def table_rows(markdown: str) -> dict[str, list[str]]:
    rows = [line.strip("|").split(" | ") for line in markdown.splitlines() if line.startswith("| ")]
    return {cells[0].strip(): [c.strip() for c in cells[1:]] for cells in rows}


def test_main_table_marks_averages_and_csv(paper_runs, tmp_path):
    table = main_table(group_cells(find_runs([paper_runs])))
    rows = table_rows(table.to_markdown())
    assert rows["Dataset"] == ["TD3+BC", "IQL", "ReBRAC", "MoReBRAC"]  # paper order, only algorithms found
    assert list(rows)[1:] == ["hopper-random-v2", "*random average*", "hopper-medium-v2", "walker2d-medium-v2",
                              "*medium average*", "*total average*"]
    assert rows["hopper-medium-v2"] == ["55.0 ± 5.0", "70.0 ± 0.0", "**101.0 ± 1.0**", "<u>100.0 ± 1.0</u>"]
    assert rows["walker2d-medium-v2"] == ["80.0 ± 0.0", "80.0 ± 0.0", "<u>90.0 ± 0.0</u>", "**95.0 ± 0.0**"]
    assert rows["hopper-random-v2"] == ["**10.0 ± 0.0**", "**10.0 ± 0.0**", "<u>5.0 ± 0.0</u>", "–"]  # a tie
    assert rows["*random average*"] == ["**10.0**", "**10.0**", "<u>5.0</u>", "–"]  # MoReBRAC lacks the row
    assert rows["*medium average*"] == ["67.5", "75.0", "<u>95.5</u>", "**97.5**"]
    assert rows["*total average*"] == ["48.3", "<u>53.3</u>", "**65.3**", "–"]
    assert "400 updates" in table.note

    main(["main", str(paper_runs), "--out", str(tmp_path / "out")])
    assert (tmp_path / "out" / "main.md").read_text() == table.to_markdown()
    with open(tmp_path / "out" / "main.csv") as f:
        records = list(csv.DictReader(f))
    by_row = {(r["type"], r["dataset"]): r for r in records}
    hopper = by_row["medium", "hopper-medium-v2"]
    assert float(hopper["ReBRAC mean"]) == 101.0 and float(hopper["ReBRAC std"]) == 1.0
    assert hopper["ReBRAC seeds"] == "2" and hopper["TD3+BC seeds"] == "2"
    assert float(by_row["medium", "average"]["MoReBRAC mean"]) == 97.5
    assert by_row["medium", "average"]["MoReBRAC std"] == ""
    assert by_row["random", "average"]["MoReBRAC mean"] == ""
    assert float(by_row["all", "average"]["TD3+BC mean"]) == pytest.approx(145 / 3, abs=1e-4)


def test_builder_prints_the_run_folders_of_each_cell(paper_runs, tmp_path, capsys):
    assert main(["main", str(paper_runs), "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.strip().startswith("hopper-medium-v2 / ReBRAC:"))
    assert "2 seeds [0, 1]" in line and "400 updates" in line
    assert all(str(paper_runs / f"rebrac-hopper-medium-v2-{run}") in line for run in "ab")
    assert "no_vae" not in out.split("| Dataset")[0]  # the ablation variant is not a main-table cell


def test_pooled_seeds_give_the_std_over_all_of_them(tmp_path):
    write_run(tmp_path, "a", "rebrac", [10, 20], seed=0)
    b = write_run(tmp_path, "b", "rebrac", [30, 40], seed=2, scan_unroll=4)  # speed knobs: may differ
    config = yaml.safe_load((b / "config.yaml").read_text())
    config["rebrac"]["fused_critic"] = True  # a retired kernel switch, still in older run folders
    (b / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    (cell,) = group_cells(find_runs([tmp_path])).values()
    assert sorted(cell.seeds) == [0, 1, 2, 3]
    assert cell.mean == 25.0 and cell.std == pytest.approx(np.std([10, 20, 30, 40]))
    updates, scores = cell.curve()
    assert updates.tolist() == [200, 400] and scores.shape == (2, 4)


def test_the_note_lists_differing_cells_in_the_same_order_whatever_the_folder_order(tmp_path):
    runs = [write_run(tmp_path, f"{alg}-{d}", alg, [50], d, num_epochs=epochs)
            for d in ("hopper-medium-v2", "walker2d-medium-v2")
            for alg, epochs in (("rebrac", 4), ("iql", 4), ("td3_bc", 6))]
    notes = {main_table(group_cells(find_runs(order))).note for order in (runs, runs[::-1])}
    assert len(notes) == 1
    (note,) = notes
    assert "400 updates (except hopper-medium-v2 / TD3+BC: 600; walker2d-medium-v2 / TD3+BC: 600)" in note


def test_refuses_different_datasets_in_one_cell(tmp_path):
    a = write_run(tmp_path, "by-name", "rebrac", [50])
    b = write_run(tmp_path, "by-file", "rebrac", [60], seed=1, dataset="", dataset_path="/data/hopper_medium-v2.hdf5")
    with pytest.raises(TableError, match="different datasets") as error:
        group_cells(find_runs([tmp_path]))
    assert str(a) in str(error.value) and str(b) in str(error.value)
    assert "hopper-medium-v2 / ReBRAC" in str(error.value)
    assert "move the others out of the folders given" in str(error.value)  # and what to do about it


def test_refuses_different_update_counts_in_one_cell(tmp_path):
    a = write_run(tmp_path, "short", "iql", [50])
    b = write_run(tmp_path, "long", "iql", [60], seed=1, num_epochs=8)
    with pytest.raises(TableError, match=r"different update counts .* choose one count with --updates N "
                                         r"\(`make table UPDATES=N`\), N one of 400, 800, or give only") as error:
        group_cells(find_runs([tmp_path]))
    assert str(a) in str(error.value) and str(b) in str(error.value)
    (cell,) = group_cells(find_runs([tmp_path]), updates=800).values()  # --updates keeps one count
    assert [run.path for run in cell.runs] == [b]
    assert main(["main", str(tmp_path), "--out", str(tmp_path / "out")]) == 2  # the CLI refuses too


def test_cells_of_different_update_counts_are_never_ranked_or_averaged_together(tmp_path):
    for dataset, by_alg in {"hopper-medium-v2": {"rebrac": (4, 100), "iql": (4, 70), "morebrac": (8, 120),
                                                 "td3_bc": (8, 50)},
                            "walker2d-medium-v2": {"rebrac": (4, 90), "iql": (4, 80), "morebrac": (4, 95)}}.items():
        for alg, (epochs, score) in by_alg.items():
            write_run(tmp_path, f"{alg}-{dataset}", alg, [score], dataset, num_epochs=epochs)
    table = main_table(group_cells(find_runs([tmp_path])))
    rows = table_rows(table.to_markdown())
    assert list(rows)[1:] == ["hopper-medium-v2 (800 updates)", "hopper-medium-v2 (400 updates)",
                              "walker2d-medium-v2 (400 updates)", "*medium average* (400 updates)"]
    # MoReBRAC's 800-update 120 is best only among the 800-update cells; at 400 ReBRAC leads hopper
    assert rows["hopper-medium-v2 (800 updates)"] == ["<u>50.0 ± 0.0</u>", "–", "–", "**120.0 ± 0.0**"]
    assert rows["hopper-medium-v2 (400 updates)"] == ["–", "<u>70.0 ± 0.0</u>", "**100.0 ± 0.0**", "–"]
    # an average needs every dataset at one count: MoReBRAC has walker2d at 400 but hopper only at 800
    assert rows["*medium average* (400 updates)"] == ["–", "<u>75.0</u>", "**95.0**", "–"]
    assert "a row per count" in table.note
    main(["main", str(tmp_path), "--out", str(tmp_path / "out")])
    with open(tmp_path / "out" / "main.csv") as f:
        records = {(r["dataset"], r["updates"]): r for r in csv.DictReader(f)}
    assert records["hopper-medium-v2", "800"]["MoReBRAC mean"] == "120.0"
    assert records["hopper-medium-v2", "400"]["MoReBRAC mean"] == ""
    assert records["average", "400"]["ReBRAC mean"] == "95.0"


def test_a_row_of_one_cell_has_no_marks_and_one_length_keeps_plain_rows(tmp_path):
    write_run(tmp_path, "a", "rebrac", [50])
    write_run(tmp_path, "b", "iql", [40], "walker2d-medium-v2")
    write_run(tmp_path, "c", "rebrac", [60], "walker2d-medium-v2")
    rows = table_rows(main_table(group_cells(find_runs([tmp_path]))).to_markdown())
    assert rows["hopper-medium-v2"] == ["–", "50.0 ± 0.0"]  # nothing to rank it against
    assert rows["walker2d-medium-v2"] == ["<u>40.0 ± 0.0</u>", "**60.0 ± 0.0**"]


def test_an_ablation_change_compares_only_runs_of_one_update_count(tmp_path):
    write_run(tmp_path, "full", "morebrac", [40, 40])
    write_run(tmp_path, "no_vae_short", "morebrac", [50, 50], flags_off=["use_vae"])
    write_run(tmp_path, "no_vae_long", "morebrac", [80, 80], "walker2d-medium-v2", num_epochs=8,
              flags_off=["use_vae"])
    write_run(tmp_path, "full_long", "morebrac", [60, 60], "walker2d-medium-v2", num_epochs=8)
    write_run(tmp_path, "no_prb_long", "morebrac", [30, 30], num_epochs=8, flags_off=["use_prb"])
    table = ablation_table(group_cells(find_runs([tmp_path])))
    rows = table_rows(table.to_markdown())
    assert rows["Dataset"] == ["Full", "w/o VAE", "w/o PRB"]
    assert rows["hopper-medium-v2 (800 updates)"] == ["–", "–", "30.0"]  # no full at 800: no change shown
    assert rows["hopper-medium-v2 (400 updates)"] == ["40.0", "50.0 (+25.0%)", "–"]
    assert rows["walker2d-medium-v2 (800 updates)"] == ["60.0", "80.0 (+33.3%)", "–"]
    assert "a change compares only runs of one count" in table.note


def test_make_table_passes_updates(tmp_path):
    """`make table UPDATES=N` runs the three builders on the runs of that length only."""
    runs = tmp_path / "runs"
    write_run(runs, "short", "morebrac", [50])
    write_run(runs, "long", "morebrac", [60], seed=1, num_epochs=8)
    write_run(runs, "long_no_vae", "morebrac", [70], seed=1, num_epochs=8, flags_off=["use_vae"])
    root = os.path.join(os.path.dirname(__file__), os.pardir)
    # without UPDATES, main refuses the cell of two lengths (tested above)
    done = subprocess.run(["make", "-s", "table", f"RUNS={runs}", f"OUT={tmp_path / 'out'}", "UPDATES=800",
                           f"PYTHON={sys.executable}"], cwd=root, capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert "left out" in done.stdout and "short" in done.stdout
    assert "60.0 ± 0.0" in (tmp_path / "out" / "main.md").read_text()
    assert "70.0 (+16.7%)" in (tmp_path / "out" / "ablation.md").read_text()
    assert (tmp_path / "out" / "curves_medium.png").is_file()


def test_refuses_a_final_evaluation_at_other_updates(tmp_path):
    write_run(tmp_path, "a", "rebrac", [50])
    write_run(tmp_path, "b", "rebrac", [60], seed=1, final_updates=800)  # e.g. resumed with more epochs
    with pytest.raises(TableError, match="final evaluation at 800"):
        group_cells(find_runs([tmp_path]))


def test_refuses_other_settings_and_repeated_seeds(tmp_path):
    write_run(tmp_path, "a", "rebrac", [50])
    write_run(tmp_path, "b", "rebrac", [60], seed=1, eval_episodes=3)
    with pytest.raises(TableError, match="different settings.*eval_episodes=3.*move the others out"):
        group_cells(find_runs([tmp_path / "a", tmp_path / "b"]))
    write_run(tmp_path, "c", "rebrac", [70, 80], seed=0)
    with pytest.raises(TableError, match="seed 0 is in both.*give only one of them"):
        group_cells(find_runs([tmp_path / "a", tmp_path / "c"]))


def test_ablation_variants_come_from_the_config_not_the_name(tmp_path):
    for dataset, full in (("hopper-medium-v2", [100, 100]), ("walker2d-medium-v2", [50, 50])):
        write_run(tmp_path, f"full-{dataset}", "morebrac", full, dataset)
        write_run(tmp_path, f"zzz-{dataset}", "morebrac", [0.8 * x for x in full], dataset, flags_off=["use_vae"])
    write_run(tmp_path, "morebrac-no_vae-misnamed", "morebrac", [110], flags_off=["use_prb"])
    write_run(tmp_path, "two-off", "morebrac", [25], flags_off=["use_vae", "use_prb"])
    write_run(tmp_path, "rebrac", "rebrac", [1])  # not MoReBRAC: not in the ablation table
    table = ablation_table(group_cells(find_runs([tmp_path])))
    rows = table_rows(table.to_markdown())
    assert rows["Dataset"] == ["Full", "w/o VAE", "w/o PRB", "w/o VAE, w/o PRB"]
    assert rows["hopper-medium-v2"] == ["100.0", "80.0 (-20.0%)", "110.0 (+10.0%)", "25.0 (-75.0%)"]
    assert rows["walker2d-medium-v2"] == ["50.0", "40.0 (-20.0%)", "–", "–"]
    assert rows["*average*"] == ["75.0", "60.0 (-20.0%)", "–", "–"]

    assert main(["ablation", str(tmp_path), "--out", str(tmp_path / "out")]) == 0
    with open(tmp_path / "out" / "ablation.csv") as f:
        records = {r["dataset"]: r for r in csv.DictReader(f)}
    assert float(records["hopper-medium-v2"]["w/o PRB change %"]) == 10.0
    assert float(records["average"]["w/o VAE mean"]) == 60.0
    assert records["hopper-medium-v2"]["Full change %"] == "" and records["hopper-medium-v2"]["Full seeds"] == "2"


def test_ablation_flags_are_morebracs_switches():
    # synthesis variants the paired study sets against the defaults (docs/morebrac.md), not parts the paper ablates
    variants = {"morebrac.keep_falls", "morebrac.done_at_truncation"}
    switches = {f"morebrac.{f.name}" for f in dataclasses.fields(MoReBRACParams) if f.type in (bool, "bool")}
    assert {a.field for a in registry.get("morebrac").ablations} == (switches - variants) | {"morebrac.rollout_start"}


def test_curves_write_one_png_per_dataset_type(paper_runs, tmp_path):
    paths, used = plot_curves(group_cells(find_runs([paper_runs])), tmp_path / "figs", band="minmax")
    assert [p.name for p in paths] == ["curves_random.png", "curves_medium.png"]
    assert len(used) == 11 and all(not cell.variant for cell in used)
    assert main(["curves", str(paper_runs / "rebrac-hopper-medium-v2-a"), "--out", str(tmp_path / "cli")]) == 0
    for path in [*paths, tmp_path / "cli" / "curves_medium.png"]:
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_unfinished_runs_are_skipped(tmp_path, capsys):
    done = write_run(tmp_path, "done", "rebrac", [50])
    cut = write_run(tmp_path, "cut", "rebrac", [60], seed=1)
    (cut / "final_scores.json").unlink()
    assert [run.path for run in find_runs([tmp_path])] == [done]
    assert f"skipped {cut}: unfinished" in capsys.readouterr().out


def test_plan_names_runs_and_skips_finished_ones(tmp_path, capsys):
    out = str(tmp_path / "runs")
    planned = plan_runs(["rebrac", "morebrac"], ["hopper_medium"], 5, out, num_epochs=10, ablation=True)
    names = [run.name for run in planned]
    assert names[:3] == ["rebrac-hopper-medium-v2", "morebrac-hopper-medium-v2", "morebrac-no_vae-hopper-medium-v2"]
    assert len(names) == 2 + len(registry.get("morebrac").ablations)
    assert planned[2].argv() == ["python", "algorithms/morebrac.py", "--config", "configs/hopper_medium.yaml",
                                 "--num_seeds", "5", "--num_epochs", "10", "--output_dir", out, "--run_name",
                                 "morebrac-no_vae-hopper-medium-v2", "--morebrac.use_vae", "false"]
    write_run(out, "rebrac-hopper-medium-v2", "rebrac", [1] * 5, num_epochs=10)
    write_run(out, "morebrac-hopper-medium-v2", "morebrac", [1] * 3, num_epochs=10)  # 3 seeds, 5 planned
    assert main(["plan", "--algorithms", "rebrac", "morebrac", "--datasets", "hopper_medium", "--num_seeds", "5",
                 "--num_epochs", "10", "--output_dir", out, "--", "--wandb_mode", "disabled"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"# done: {out}/rebrac-hopper-medium-v2"
    assert lines[1].startswith(f"# conflict: {out}/morebrac-hopper-medium-v2 exists with num_seeds=3 (planned 5)")
    assert main(["plan", "--algorithms", "morebrac", "--datasets", "hopper_medium", "--num_seeds", "5",
                 "--output_dir", out, "--run"]) == 2  # conflicts stop --run before anything runs
    (tmp_path / "runs" / "rebrac-hopper-medium-v2" / "final_scores.json").unlink()  # interrupted: resume it
    main(["plan", "--algorithms", "rebrac", "--datasets", "hopper_medium", "--num_seeds", "5", "--output_dir", out])
    assert capsys.readouterr().out.splitlines()[-1] == (
        f"python algorithms/rebrac.py --resume {out}/rebrac-hopper-medium-v2")


def test_time_limited_runs_pool_only_with_runs_stopped_at_the_same_count_and_plan_resumes_them(tmp_path, capsys):
    """A run the time limit stopped counts at the updates it reached, even beside a full run of the same settings
    and time limit; two stopped at the same count pool (the limit is bookkeeping); `plan` resumes them."""
    out = tmp_path / "runs"
    name = "rebrac-hopper-medium-v2"
    write_run(out, name, "rebrac", [40, 50], num_epochs=10, final_updates=300, stopped_at_time_limit=True,
              time_limit_minutes=60.0)
    write_run(tmp_path / "full", "a", "rebrac", [60], seed=2, num_epochs=10, time_limit_minutes=60.0)
    with pytest.raises(TableError, match="different update counts"):
        group_cells(find_runs([out, tmp_path / "full"]))
    write_run(tmp_path / "other", "b", "rebrac", [30], seed=2, num_epochs=10, final_updates=300,
              stopped_at_time_limit=True, time_limit_minutes=30.0)
    (cell,) = group_cells(find_runs([out, tmp_path / "other"])).values()
    assert cell.seeds == [0, 1, 2] and cell.updates == 300 and cell.stopped_at_time_limit
    table = main_table({(cell.algorithm, cell.variant, cell.row): cell})
    assert table.note.startswith("Final D4RL normalised score after 300 updates")
    assert "Stopped at the time limit before their configured updates" in table.note
    assert main(["plan", "--algorithms", "rebrac", "--datasets", "hopper_medium", "--num_seeds", "2",
                 "--num_epochs", "10", "--output_dir", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-2] == f"# stopped at the time limit: {out}/{name}; continued by"
    assert lines[-1] == f"python algorithms/rebrac.py --resume {out}/{name}"


def test_plan_runs_jobs_at_a_time_with_a_share_of_gpu_memory_each(tmp_path, monkeypatch, capsys):
    """--jobs 2: never more than two runs at once, each its own log, and JAX told to take 45% of the GPU each."""
    out, events = tmp_path / "runs", tmp_path / "events.txt"
    fake = ("import os, sys, time; f = open(sys.argv[1], 'a'); f.write(f'start {time.time()}\\n'); f.flush(); "
            "time.sleep(1.0); print(os.environ['XLA_PYTHON_CLIENT_MEM_FRACTION']); "
            "f.write(f'end {time.time()}\\n'); sys.exit(sys.argv[2] == 'iql-hopper-medium-v2')")
    monkeypatch.setattr(PlannedRun, "argv", lambda self, *a: [sys.executable, "-c", fake, str(events), self.name])
    monkeypatch.delenv("XLA_PYTHON_CLIENT_MEM_FRACTION", raising=False)
    monkeypatch.delenv("XLA_PYTHON_CLIENT_PREALLOCATE", raising=False)
    plan = ["plan", "--algorithms", "rebrac", "td3_bc", "iql", "--datasets", "hopper_medium", "--num_seeds", "1",
            "--output_dir", str(out), "--run"]
    assert main([*plan, "--jobs", "0"]) == 2
    assert main([*plan, "--jobs", "2"]) == 1  # the fake iql run exits 1
    assert "1 of 3 runs failed: iql-hopper-medium-v2" in capsys.readouterr().err
    running, most = 0, 0
    for _, kind in sorted((float(t), k) for k, t in (line.split() for line in events.read_text().splitlines())):
        running += 1 if kind == "start" else -1
        most = max(most, running)
    assert most == 2 and events.read_text().count("start") == 3
    for name in ("rebrac", "td3_bc", "iql"):
        assert (out / f"{name}-hopper-medium-v2.log").read_text().strip() == "0.450"


@pytest.mark.parametrize("jobs", [1, 2])
def test_plan_run_stopped_by_sigterm_stops_the_runs_it_started(tmp_path, monkeypatch, jobs):
    """SIGTERM sent to the parent alone (a scheduler, `kill`) must not leave its runs going on as orphans."""
    pids = tmp_path / "pids.txt"
    fake = "import os, sys, time; open(sys.argv[1], 'a').write(f'{os.getpid()}\\n'); time.sleep(60)"
    monkeypatch.setattr(PlannedRun, "argv", lambda self, *a: [sys.executable, "-c", fake, str(pids)])
    before = signal.getsignal(signal.SIGTERM)

    def sigterm_once_all_started():  # from a thread: the main thread is inside the runner, waiting on its runs
        while not (pids.exists() and len(pids.read_text().split()) == jobs):
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=sigterm_once_all_started, daemon=True).start()
    plan = ["plan", "--algorithms", "rebrac", "td3_bc", "iql", "--datasets", "hopper_medium", "--num_seeds", "1",
            "--output_dir", str(tmp_path / "runs"), "--run", "--jobs", str(jobs)]
    with pytest.raises(SystemExit) as stopped:
        main(plan)
    assert stopped.value.code == 128 + signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is before  # the handler was only for the runner's lifetime
    started = [int(pid) for pid in pids.read_text().split()]
    assert len(started) == jobs  # the later runs never started
    for pid in started:
        with pytest.raises(ProcessLookupError):  # stopped and reaped, not orphaned
            os.kill(pid, 0)


def test_plan_compares_the_arguments_after_the_separator(tmp_path, capsys):
    """A finished folder made with other `--` settings (another dataset file, another size) is no "done"."""
    out = str(tmp_path / "runs")
    write_run(out, "rebrac-hopper-medium-v2", "rebrac", [1] * 2, dataset_path="a.hdf5", num_epochs=10,
              rebrac=dataclasses.replace(ReBRACConfig().rebrac, hidden_dim=64))
    plan = ["plan", "--algorithms", "rebrac", "--datasets", "hopper_medium", "--num_seeds", "2", "--num_epochs", "10",
            "--output_dir", out]
    assert main([*plan, "--", "--dataset_path", "a.hdf5", "--rebrac.hidden_dim", "64", "--rebrac.actor_lr=1e-3"]) == 0
    assert capsys.readouterr().out.splitlines() == [f"# done: {out}/rebrac-hopper-medium-v2"]
    assert main([*plan, "--run", "--", "--dataset_path", "b.hdf5", "--rebrac.hidden_dim", "64"]) == 2
    assert capsys.readouterr().out.splitlines()[0] == (
        f"# conflict: {out}/rebrac-hopper-medium-v2 exists with dataset_path='a.hdf5' (planned b.hdf5); "
        f"pick another --output_dir")


def test_rows_are_named_after_the_file_a_run_read():
    from experiments.results import dataset_row

    assert dataset_row({"dataset": "hopper-medium-v2"}) == ("hopper-medium-v2", "medium", "hopper")
    d4rl_file = {"dataset": "hopper-medium-v2", "dataset_path": "/d/hopper_medium_replay-v2.hdf5"}
    assert dataset_row(d4rl_file) == ("hopper-medium-replay-v2", "medium-replay", "hopper")
    # A self-collected file under a D4RL config is its own row, never the D4RL dataset the config names.
    own = {"dataset": "hopper-medium-v2", "dataset_path": "/d/hopper_sac.hdf5", "env": ""}
    assert dataset_row(own) == ("hopper_sac", "other", "hopper")


def test_committed_run_folders_rebuild_their_tables(tmp_path):
    """The builder rebuilds the tables committed in docs/results/ from their run folders exactly."""
    results = os.path.join(os.path.dirname(__file__), os.pardir, "docs", "results")
    short, based = os.path.join(results, "gpu_h100_short_runs"), os.path.join(results, "gpu_h100_model_based_runs")
    runs = find_runs([os.path.join(short, "runs"), os.path.join(based, "runs")], log=lambda _: None)
    assert sorted({run.algorithm for run in runs}) == sorted(registry.NAMES)
    for folder, command in ((os.path.join(results, "cpu_ablation"), "ablation"), (short, "main")):
        assert main([command, os.path.join(folder, "runs"), "--out", str(tmp_path / command)]) == 0
        for suffix in (".md", ".csv"):
            with open(os.path.join(folder, command + suffix)) as committed:
                assert (tmp_path / command / (command + suffix)).read_text() == committed.read()


def test_the_table_builder_does_not_import_jax():
    """Tables are made on any machine in a fraction of a second: the lab reads run folders without the runtime's
    JAX-heavy modules (the registry imports an algorithm's config class only when asked)."""
    import subprocess

    code = "import sys, experiments.tables; sys.exit(', '.join(m for m in ('jax', 'flax') if m in sys.modules) or 0)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False,
                          cwd=os.path.join(os.path.dirname(__file__), os.pardir))
    assert proc.returncode == 0, proc.stderr
