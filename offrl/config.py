"""A config dataclass (its dataclass-typed fields are its sections) from a YAML file, shared fields at the top and
one section per algorithm (other programs' sections ignored, a misspelling of its own refused), and the command
line (full names only; --help shows each field's comment). Booleans are true/false, yes/no or 1/0, integers whole
numbers, unknown keys errors; every `validate()` runs at load. Scripts load via `offrl.run_dir.load_config`."""

import argparse
import copy
import dataclasses
import difflib
import functools
import inspect
import math
import os
import re
import sys
import typing
from pathlib import Path

import yaml

from offrl.cli import ExpectedError


class ConfigError(ExpectedError, ValueError):
    """A config that cannot be used as written: the message names the field (dotted) and the value."""

    exit_code = 2


def drop_retired(tree: dict, retired) -> None:
    """Remove the dotted fields `retired` names (a config class's `retired_fields`) from a file's mapping, in place:
    older run folders' config.yaml still hold them."""
    for dotted in retired:
        *parents, leaf = dotted.split(".")
        node = tree
        for key in parents:
            node = node.get(key) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(leaf, None)


class FieldError(ConfigError):  # raised by a `validate()` with the field's own name; validate_config adds the section
    def __init__(self, field: str, message: str):
        super().__init__(f"{field} {message}")
        self.field, self.message = field, message


def section_fields(config_class: type) -> tuple[str, ...]:
    hints = typing.get_type_hints(config_class)
    return tuple(f.name for f in dataclasses.fields(config_class) if dataclasses.is_dataclass(hints[f.name]))


def one_edit_apart(a: str, b: str) -> bool:
    """Whether `b` is `a` with one character inserted, deleted, replaced, or two neighbours swapped."""
    if a == b or abs(len(a) - len(b)) > 1:
        return False
    if len(a) == len(b):
        d = [i for i in range(len(a)) if a[i] != b[i]]
        return len(d) == 1 or (len(d) == 2 and d[1] == d[0] + 1 and (a[d[0]], a[d[1]]) == (b[d[1]], b[d[0]]))
    short, long = sorted((a, b), key=len)
    return any(long[:i] + long[i + 1:] == short for i in range(len(long)))


def select_fields(raw, config_class: type, sections: tuple[str, ...], source: str) -> dict:
    """The part of a config file's mapping that `config_class` reads: its shared fields and `sections`."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: expected a mapping of config fields, got {type(raw).__name__}")
    fields, own = [f.name for f in dataclasses.fields(config_class)], section_fields(config_class)
    other = sorted(k for k, v in raw.items() if k not in fields and isinstance(v, dict))
    misspelt = ", ".join(f"{k!r} (did you mean {s!r}?)" for k in other for s in own if one_edit_apart(k, s))
    if misspelt:
        raise ConfigError(f"{source}: unknown config section {misspelt}; {config_class.__name__} reads the sections "
                          f"{list(own)}")
    unknown = sorted(set(raw) - set(fields) - set(other))
    if unknown:
        raise ConfigError(f"{source}: unknown config keys {unknown}; allowed: {sorted(fields)}, and other "
                          f"programs' sections (mappings) are skipped")
    return {k: v for k, v in raw.items() if k in fields and (k in sections or k not in own)}


class CommandLineValue(str):
    """An option's value as typed on the command line (or one of a --sweep's values): a string that its field's type
    decodes, a list field's read as YAML ('[a, b]'), and errors name the command line as its source. A config
    file's values are strings too (`read_yaml`), but its lists are already lists."""


class StrictLoader(yaml.BaseLoader):
    """BaseLoader that refuses a key given twice in one mapping (YAML lets the last one win without a word)."""

    def construct_mapping(self, node, deep=False):
        seen = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r} (first on line {seen[key] + 1}, again on line "
                                f"{key_node.start_mark.line + 1}): remove one of them", key_node.start_mark)
            seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


def read_yaml(text: str):
    """YAML with every scalar a string, read by its field's type as the command line's (YAML 1.1's on/off: no);
    a duplicate key is an error."""
    return yaml.load(text, Loader=StrictLoader)


def decode_value(name: str, value, kind, source: str):
    """`value` (a string, list or mapping from `read_yaml`, or `CommandLineValue`) as a field of type `kind`."""
    def bad(expected):
        return ConfigError(f"{name}: expected {expected}, got {str(value)!r} "
                           f"({'command line' if isinstance(value, CommandLineValue) else source})")
    if dataclasses.is_dataclass(kind):
        if not isinstance(value or {}, dict):
            raise bad(f"a section (a mapping of {kind.__name__}'s fields)")
        return decode_dataclass(kind, value or {}, source, prefix=f"{name}.")
    if typing.get_origin(kind) is list:
        try:
            items = (read_yaml(value) or []) if isinstance(value, CommandLineValue) else value
        except yaml.YAMLError:
            items = None
        if not isinstance(items, list):
            raise bad("a list such as '[a, b]'")
        from_command_line = isinstance(value, CommandLineValue)
        return [decode_value(f"{name}[{i}]", CommandLineValue(x) if from_command_line else x, typing.get_args(kind)[0],
                             source) for i, x in enumerate(items)]
    text = value.strip() if isinstance(value, str) else None
    if kind is str and text is not None:  # '' on a command line is an empty value; in a file YAML has unquoted it
        return "" if isinstance(value, CommandLineValue) and text in ('""', "''") else str(value)
    if kind is bool and text is not None and text.lower() in ("true", "yes", "1", "false", "no", "0"):
        return text.lower() in ("true", "yes", "1")
    try:
        number = float(text)
    except (TypeError, ValueError):
        number = None
    if kind is int and number is not None and math.isfinite(number) and number.is_integer():
        return int(text) if re.fullmatch(r"[+-]?\d+", text) else int(number)  # 1e6 too
    if kind is float and number is not None:
        return number
    expected = {bool: "true or false (or yes/no, 1/0)", int: "an integer", float: "a number", str: "a string"}
    raise bad(expected[kind]) if kind in expected else TypeError(f"{name}: fields of type {kind} are not supported")


def decode_dataclass(cls: type, raw: dict, source: str, prefix: str = ""):
    hints, names = typing.get_type_hints(cls), [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(raw) - set(names))
    if unknown:
        raise ConfigError(f"{source}: unknown config keys {[prefix + k for k in unknown]}; "
                          f"{prefix.rstrip('.') or cls.__name__} has {names}")
    try:
        return cls(**{k: decode_value(prefix + k, v, hints[k], source) for k, v in raw.items()})
    except ValueError as error:  # a __post_init__ check
        raise ConfigError(str(error)) from error


def validate_config(config, prefix: str = "") -> None:
    """Every `validate()` of `config` and its sections, innermost first; a FieldError comes back dotted."""
    for f in dataclasses.fields(config):
        if dataclasses.is_dataclass(getattr(config, f.name)):
            validate_config(getattr(config, f.name), f"{prefix}{f.name}.")
    try:
        getattr(config, "validate", lambda: None)()
    except FieldError as error:
        raise ConfigError(f"{prefix}{error.field} {error.message}") from None
    for f in dataclasses.fields(config):  # after the field's own check, whose message says more
        value = getattr(config, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{prefix}{f.name} must be a finite number (no field takes inf or nan: config.yaml "
                              f"could not record it), got {value!r}")


@functools.cache
def field_comments(cls: type) -> dict[str, str]:
    """Each field's comment in the source of `cls` and its bases: the one on its line, or the lines just above."""
    comments = {}
    for klass in reversed([k for k in cls.__mro__ if dataclasses.is_dataclass(k)]):
        above = []
        for line in (line.strip() for line in inspect.getsource(klass).splitlines()[1:]):
            field = re.match(r"(\w+): [^=]+?(?: = [^#]+?)?\s*(?:#\s*(.*))?$", line)
            if field and not line.startswith("#"):
                comments[field[1]] = field[2] or " ".join(above)
            above = above + [line[1:].strip()] if line.startswith("#") else []
    return comments


def parse_options(config_class: type, argv: list[str] | None = None,
                  extra_options: dict[str, tuple[str, str]] | None = None, extra_title: str = "other options",
                  hints: dict[str, str] | None = None) -> dict:
    """The options given, {dotted field: CommandLineValue} ("config": --config; --sweep once per field); --help
    prints, exits. `extra_options` ({name: (metavar, help)}, listed under `extra_title`) take one value each and come
    back under their names; an unknown option is refused with the nearest names, or the option `hints` gives for it."""
    def refuse(message):
        raise ConfigError(f"command line: {message} (see --help)")

    argv = list(sys.argv[1:] if argv is None else argv)
    for_help = bool({"-h", "--help"} & set(argv))
    parser = argparse.ArgumentParser(description=(sys.modules[config_class.__module__].__doc__ or "").split("\n")[0],
                                     allow_abbrev=False)
    parser.error = refuse
    parser.add_argument("--config", metavar="FILE", default=argparse.SUPPRESS, help="a YAML config: shared fields "
                        "at the top, one section per algorithm (e.g. configs/hopper_medium.yaml); options override it")
    parser._negative_number_matcher = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|nan)$")  # "-1e-3"

    def add(group, cls, prefix, defaults):
        hints, comments = typing.get_type_hints(cls), field_comments(cls) if for_help else {}
        for f in dataclasses.fields(cls):
            kind, sweep = hints[f.name], f.name == "sweep" and not prefix
            if dataclasses.is_dataclass(kind):
                add(parser.add_argument_group(prefix + f.name), kind, f"{prefix}{f.name}.", getattr(defaults, f.name))
                continue
            group.add_argument(f"--{prefix}{f.name}", dest=prefix + f.name, type=CommandLineValue,
                               action="append" if sweep else "store",
                               metavar="SECTION.FIELD=V1,V2,..." if sweep else getattr(kind, "__name__", str(kind)),
                               default=getattr(defaults, f.name) if for_help else argparse.SUPPRESS,
                               help=(comments.get(f.name, "").replace("%", "%%") + " (default: %(default)s)").lstrip())
    add(parser, config_class, "", config_class())
    extra = parser.add_argument_group(extra_title) if extra_options else None
    for name, (metavar, help_text) in (extra_options or {}).items():
        extra.add_argument(f"--{name}", dest=name, type=CommandLineValue, metavar=metavar, default=argparse.SUPPRESS,
                           help=help_text.replace("%", "%%"))
    options, unknown = parser.parse_known_args(argv)
    if unknown:
        names = [a.dest for a in parser._actions if a.option_strings and a.dest != "help"]
        guesses, retired = {}, getattr(config_class, "retired_fields", {})
        for token in unknown:
            name = token[2:].partition("=")[0] if token.startswith("--") else ""
            if name in retired:
                refuse(f"--{name} no longer exists: {retired[name]}; leave it out")
            guess = name and nearest_option(name, names, hints or {})
            if guess:
                guesses[name] = guess
        shown = "; ".join(f"--{name}: did you mean {guess}?" for name, guess in guesses.items())
        if len(guesses) == 1:
            shown = f"did you mean {next(iter(guesses.values()))}?"
        refuse(f"unrecognized arguments: {' '.join(unknown)}" + (f" ({shown})" if shown else ""))
    return vars(options)


def nearest_option(name: str, options: list[str], hints: dict[str, str]) -> str:
    """What an unknown `--name` most likely meant: its hint, the options it is the last part of (`--actor_lr`:
    `--rebrac.actor_lr`), or the closest option, its name or last part one typo away; '' for none."""
    if name in hints:
        return hints[name]
    by_part = {}
    for option in options:
        by_part.setdefault(option, []).append(option)
        by_part.setdefault(option.rpartition(".")[2], []).append(option)
    close = by_part.get(name) or [o for part in difflib.get_close_matches(name, list(by_part), n=1, cutoff=0.7)
                                  for o in by_part[part]]
    return " or ".join(f"--{o}" for o in sorted(set(close)))


def read_file(path: str) -> dict:
    if path and not os.path.exists(path):
        raise ConfigError(f"config file {path!r} not found")
    try:
        return (read_yaml(Path(path).read_text()) or {}) if path else {}
    except yaml.constructor.ConstructorError as error:  # a duplicate key (StrictLoader): its own message
        raise ConfigError(f"{path}: {error.problem}") from None
    except yaml.YAMLError as error:
        raise ConfigError(f"{path}: not valid YAML ({' '.join(str(error).split())})") from None


def build_config(config_class: type, sections, raw, options: dict, source: str):
    """`config_class` from a file's mapping `raw` with `options` over it, reading the shared fields and `sections` (a
    name or names; None: all; one not named keeps its defaults), decoded and validated."""
    own = section_fields(config_class)
    sections = own if sections is None else (sections,) if isinstance(sections, str) else tuple(sections)
    assert set(sections) <= set(own), f"{sections} are not all sections of {config_class.__name__}"
    tree = copy.deepcopy(select_fields(raw, config_class, sections, source))  # options must not change `raw`
    drop_retired(tree, getattr(config_class, "retired_fields", {}))
    if tree.pop("resume", None):
        raise ConfigError(f"{source}: resume is set in the file; continue a run with --resume DIR on the command "
                          f"line instead")
    for dotted, value in options.items():
        *parents, leaf = dotted.split(".")
        node = tree
        for key in parents:
            node = node.setdefault(key, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{source}: {key} is not a section")
        node[leaf] = value
    config = decode_dataclass(config_class, tree, source)
    validate_config(config)
    return config
