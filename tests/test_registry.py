"""The lab's registry says what the algorithms are, and the runtime below it names none of them."""

import ast
import dataclasses
import typing
from pathlib import Path

import pytest
import yaml

from experiments import registry
from offrl.config import section_fields

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("entry", registry.ALGORITHMS, ids=lambda a: a.name)
def test_each_entry_matches_its_script_and_config_class(entry):
    config_class = entry.config_class()
    assert config_class.algorithm == entry.name  # what its run folders record (run.json)
    assert set(section_fields(config_class)) == set(entry.sections)
    assert (REPO / entry.script).is_file()
    assert entry.config.partition(":")[0].replace(".", "/") + ".py" == entry.script
    flat = {}
    for section in section_fields(config_class):
        params = typing.get_type_hints(config_class)[section]
        hints = typing.get_type_hints(params)
        flat.update({f"{section}.{f.name}": (hints[f.name], f.default) for f in dataclasses.fields(params)})
    for ablation in entry.ablations:
        kind, default = flat[ablation.field]
        assert default != ablation.value and isinstance(ablation.value, kind), ablation  # the full algorithm differs
        if kind is bool:
            assert default is True and ablation.value is False, ablation
    assert len({a.slug for a in entry.ablations}) == len(entry.ablations)


def test_names_are_unique_and_unknown_ones_refused():
    assert len(set(registry.NAMES)) == len(registry.NAMES)
    with pytest.raises(registry.UnknownAlgorithm, match="no algorithm 'nope'"):
        registry.get("nope")


def test_every_section_of_the_shared_configs_is_a_registered_algorithms():
    """offrl skips any mapping it does not read as another program's section; the committed files' sections must
    each be read by some registered algorithm, so a misspelt one cannot hide in them."""
    known = {s for entry in registry.ALGORITHMS for s in entry.sections}
    for path in sorted((REPO / "configs").glob("*.yaml")):
        raw = yaml.safe_load(path.read_text()) or {}
        sections = {k for k, v in raw.items() if isinstance(v, dict)}
        assert sections <= known, (path.name, sorted(sections - known))


def _docstrings(tree) -> set[int]:
    return {id(node.body[0].value) for node in ast.walk(tree)
            if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
            and node.body and isinstance(node.body[0], ast.Expr) and isinstance(node.body[0].value, ast.Constant)}


def test_offrl_code_names_no_algorithm():
    """No identifier or string of offrl/ (docstrings aside) is an algorithm's name or one of its dotted fields:
    adding an algorithm never means editing the runtime library."""
    names = set(registry.NAMES)
    long_names = {n for n in names if len(n) > 4}
    allowed = {("train_config.py", "morebrac")}  # TrainConfig.wandb_project's default: the project's name

    def named(word: str) -> bool:
        word = word.lower()
        return any(n in word for n in long_names) or bool(names & set(word.split("_")))

    found = []
    for path in sorted((REPO / "offrl").glob("*.py")):
        tree = ast.parse(path.read_text())
        skip = _docstrings(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in skip:
                text = node.value.lower().lstrip("-")
                if (path.name, text) not in allowed and (text in names or any(text.startswith(f"{n}.")
                                                                              for n in names)):
                    found.append((path.name, node.lineno, node.value))
            for word in ([node.id] if isinstance(node, ast.Name) else [node.attr] if isinstance(node, ast.Attribute)
                         else [node.name] if isinstance(node, (ast.FunctionDef, ast.ClassDef)) else
                         [node.arg] if isinstance(node, ast.arg) else []):
                if named(word):
                    found.append((path.name, node.lineno, word))
    assert not found


def test_nothing_below_the_lab_imports_it():
    """offrl/, world_model/ and algorithms/ run without experiments/: the lab sits above them."""
    found = []
    for package in ("offrl", "world_model", "algorithms"):
        for path in sorted((REPO / package).glob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                modules = ([a.name for a in node.names] if isinstance(node, ast.Import)
                           else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
                found += [(f"{package}/{path.name}", m) for m in modules if m.split(".")[0] == "experiments"]
    assert not found
