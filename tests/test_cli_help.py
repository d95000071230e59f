"""`--help` works for every script and lists its fields.

Each field's help text is its comment, and argparse %-formats help strings, so a comment with a `%` would crash
`--help` unless escaped (offrl/config.py escapes it). Each script's own `main(["--help"])` is the path
`python <script> --help` takes (load_config, argparse), without a new interpreter's imports per script.
"""

import pytest

from algorithms import iql, more, morebrac, rebrac, sac_rnd, td3_bc
from world_model import train as world_model_train

# script -> (its main, one field of each section it reads)
SCRIPTS = {
    "algorithms/rebrac.py": (rebrac.main, ["--rebrac.actor_bc_coef"]),
    "algorithms/morebrac.py": (morebrac.main, ["--rebrac.actor_bc_coef", "--morebrac.salient_quantile",
                                               "--world_model.horizon"]),
    "algorithms/td3_bc.py": (td3_bc.main, ["--td3_bc.alpha"]),
    "algorithms/iql.py": (iql.main, ["--iql.iql_tau"]),
    "algorithms/sac_rnd.py": (sac_rnd.main, ["--sac_rnd.actor_beta"]),
    "algorithms/more.py": (more.main, ["--td3_bc.alpha", "--more.K_pen", "--world_model.horizon"]),
    "world_model.train": (world_model_train.main, ["--world_model.horizon"]),
}


@pytest.mark.parametrize("script", list(SCRIPTS))
def test_help_lists_the_fields(script, capsys):
    main, fields = SCRIPTS[script]
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code in (0, None)
    out = capsys.readouterr().out
    for flag in ["--num_seeds", "--normalize_states", *fields]:
        assert flag in out, f"{script} --help does not list {flag}"


def test_a_percent_sign_in_a_comment_is_printed_as_written(capsys):
    with pytest.raises(SystemExit):
        morebrac.main(["--help"])
    assert "top and bottom 10 % of a round's accepted rewards" in " ".join(capsys.readouterr().out.split())



def test_the_lab_command_lists_its_subcommands_and_algorithms(capsys):
    from experiments import registry, tables

    with pytest.raises(SystemExit) as exit_info:
        tables.main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: python -m experiments.tables") and "{plan,main,ablation,curves,sweep}" in out
    with pytest.raises(SystemExit):
        tables.main(["plan", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert f"default: all of {' '.join(registry.NAMES)}" in out


@pytest.mark.parametrize("argv, shown", [(["main", "--help"], "(default: docs/results)"),
                                         (["plan", "--help"], "where the run folders go (default: runs)"),
                                         (["sweep", "--help"], "digits after the point (default: 1)")])
def test_the_lab_command_shows_its_defaults(argv, shown, capsys):
    from experiments import tables

    with pytest.raises(SystemExit):
        tables.main(argv)
    assert shown in " ".join(capsys.readouterr().out.split())


def test_an_option_without_help_still_shows_its_default():
    import argparse

    from offrl.cli import HelpFormatter

    parser = argparse.ArgumentParser(formatter_class=HelpFormatter)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--out", help="where")
    parser.add_argument("--flag", action="store_true", help="a switch")
    text = " ".join(parser.format_help().split())
    assert "--batch BATCH default: 1024" in text and "--out OUT where -" in text + " -"
    assert "(default: False)" not in text and "(default: None)" not in text
