"""Configuration: one YAML file per dataset, shared fields at the top and one section per algorithm.

    dataset: walker2d-medium-v2
    algo_a: {actor_lr: 3e-4, batch_size: 256}
    algo_b: {...}

A config class is the shared fields (`TrainConfig`) plus its sections, fields whose type is a dataclass
(`section_fields`). It reads the shared fields and its sections; any other key whose value is a mapping is another
program's section and is skipped, unless its name is one edit away from one of the class's own sections (a
misspelling, refused); any other key is an error. Every field can be overridden on the command line
(`--num_seeds 5`, `--algo_a.actor_lr 1e-3`); pyrallis builds the options and the --help text from the config
dataclass.

Values mean what they say. Options are matched by their full names only (`--num_s` is an error, not num_seeds);
booleans are true/false, yes/no or 1/0 (any case), integers are whole numbers (1.5 is refused, not truncated),
and every config dataclass's `validate()` runs when the config is loaded (`validate_config`), before any data
are read or models trained: an error names the field dotted, its value and where it came from.
"""

import argparse
import copy
import dataclasses
import functools
import math
import os
import re
import sys
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, TypeVar

import pyrallis
import pyrallis.argparsing
import pyrallis.utils
import pyrallis.wrappers.docstring
import pyrallis.wrappers.field_wrapper
import yaml

from offrl.cli import ExpectedError
from offrl.envs import env_spec, parse_dataset_name

# pyrallis looks up each field's help text with inspect.getsource(its dataclass), which parses the whole module
# again for every field, for every load_config (docs/benchmarks.md has the cost). The source does not change while
# the process runs, so the lookups are cached.
pyrallis.wrappers.docstring.get_attribute_docstring = functools.lru_cache(maxsize=None)(
    pyrallis.wrappers.docstring.get_attribute_docstring)

# A field's help text is its comment, and argparse %-formats every help string (for "%(default)s"), so a comment
# such as "10 % of ..." would make --help crash. Escape it where pyrallis hands it to argparse: argparse's own
# "(default: ...)" suffix is added after, and group descriptions, which argparse does not %-format, are untouched.
_field_help = pyrallis.wrappers.field_wrapper.FieldWrapper.help


def _escaped_field_help(self):
    text = _field_help.fget(self)
    return text.replace("%", "%%") if text else text


pyrallis.wrappers.field_wrapper.FieldWrapper.help = property(_escaped_field_help, _field_help.fset)

WANDB_MODES = ("online", "offline", "disabled")
SEED_LOOP_MODES = ("auto", "on", "off")
# What `--resume DIR` may change: how long the run goes on and how it is run or logged, not what it trains.
RESUME_OVERRIDES = ("num_epochs", "time_limit_minutes", "eval_every", "num_devices", "scan_unroll", "wandb_mode",
                    "wandb_project", "world_model.cache_dir", "world_model.lstm_schedule")


@dataclass
class TrainConfig:
    """Fields every algorithm shares: data, seeds, schedule, evaluation and outputs."""

    dataset: str = ""  # D4RL name such as hopper-medium-v2, or "minari:<id>" for a local Minari dataset
    dataset_path: str = ""  # any D4RL-format hdf5 file or Minari folder; overrides the name's location
    env: str = ""  # hopper | halfcheetah | walker2d; empty: from the dataset name or file metadata
    seed: int = 0  # seeds seed, seed + 1, ..., seed + num_seeds - 1 are trained
    num_seeds: int = 1  # independent seeds trained together in one vmapped program
    num_devices: int = 0  # devices the seeds are split over (0: the most that split num_seeds evenly)
    # seeds one after another (lax.map), so seed k's bits do not depend on num_seeds (offrl/seeds.py), or vmapped
    # together; auto: the loop on one CPU device, vmap on GPUs
    seed_loop: str = "auto"
    num_epochs: int = 1000
    updates_per_epoch: int = 1000  # gradient updates inside one jitted epoch
    scan_unroll: int = 1  # unroll factor of the update scan: a speed knob, the updates are the same
    eval_every: int = 5  # epochs between evaluations (and checkpoints)
    eval_episodes: int = 10  # episodes per seed
    eval_seed: int = 0  # episode j of every evaluation resets its environment with seed eval_seed + j
    # Stop at the end of the first epoch that ends past this many minutes of training in this process (compiling
    # included; a resumed run counts from its resume), then evaluate, checkpoint and write the final outputs with
    # the updates reached; `--resume` continues to num_epochs. 0: no limit.
    time_limit_minutes: float = 0.0
    normalize_states: bool = True
    output_dir: str = "runs"
    run_name: str = ""  # empty: <algorithm>-<dataset>-seed<seed>-<time>
    wandb_mode: str = "offline"  # online | offline | disabled
    wandb_project: str = "morebrac"
    resume: str = ""  # a run folder: continue it from its last checkpoint with its saved config
    # A hyperparameter grid trained beside the seeds in one program: "section.field=v1,v2,..." per swept field,
    # repeatable (--sweep rebrac.actor_bc_coef=0.01,0.1 --sweep rebrac.tau=0.005,0.01); docs/sweeps.md
    sweep: list[str] = field(default_factory=list)

    algorithm: ClassVar[str] = ""  # the algorithm a subclass trains, as its run folders name it
    # A subclass's dotted fields that, like RESUME_OVERRIDES, change how it runs and not what it trains.
    resume_overrides: ClassVar[tuple[str, ...]] = ()
    # The dotted fields `--sweep` may vary (offrl/sweep.py): floats that the algorithm reads as arrays, never in
    # shapes or Python control flow; () for an algorithm without sweeps.
    sweepable: ClassVar[tuple[str, ...]] = ()
    # Why a field or a whole section cannot be swept, where its type alone does not say (offrl.sweep.refusal).
    sweep_refusals: ClassVar[dict[str, str]] = {}

    def validate(self) -> None:
        for name in ("num_seeds", "num_epochs", "updates_per_epoch", "scan_unroll", "eval_every", "eval_episodes"):
            at_least(self, name, 1)
        at_least(self, "num_devices", 0)
        if not (math.isfinite(self.time_limit_minutes) and self.time_limit_minutes >= 0):
            raise FieldError("time_limit_minutes", f"must be 0 (no limit) or more, got {self.time_limit_minutes!r}")
        one_of(self, "wandb_mode", WANDB_MODES)
        one_of(self, "seed_loop", SEED_LOOP_MODES)
        if any(sep and sep in self.run_name for sep in ("/", "\\", os.sep, os.altsep)) or self.run_name in (".", ".."):
            raise FieldError("run_name", f"must be a folder name without path separators (the folder is made in "
                                         f"output_dir), got {self.run_name!r}")
        if self.env:
            try:
                env_spec(self.env)
            except ValueError as error:
                raise FieldError("env", str(error).removeprefix("unknown environment ")) from None
        if self.dataset.startswith("minari:"):
            if not self.dataset.removeprefix("minari:"):
                raise FieldError("dataset", "'minari:' needs a dataset id after the colon, e.g. "
                                            "'minari:mujoco/hopper/medium-v0'")
        elif self.dataset and not (self.dataset_path and self.env):  # the name tells the environment
            try:
                parse_dataset_name(self.dataset)
            except ValueError as error:
                raise FieldError("dataset", str(error).removeprefix("unknown dataset name ")) from None


class ConfigError(ExpectedError, ValueError):
    """A config that cannot be used as written: the message names the field (dotted) and the value."""

    exit_code = 2


C = TypeVar("C", bound=TrainConfig)


def section_fields(config_class: type) -> tuple[str, ...]:
    """The sections of a config class: its fields whose type is a dataclass, in field order."""
    hints = typing.get_type_hints(config_class)
    return tuple(f.name for f in dataclasses.fields(config_class) if dataclasses.is_dataclass(hints[f.name]))


def one_edit_apart(a: str, b: str) -> bool:
    """Whether `b` is `a` with one character inserted, deleted, replaced, or two neighbours swapped."""
    if a == b or abs(len(a) - len(b)) > 1:
        return False
    if len(a) == len(b):
        differ = [i for i in range(len(a)) if a[i] != b[i]]
        return len(differ) == 1 or (len(differ) == 2 and differ[1] == differ[0] + 1
                                    and a[differ[0]] == b[differ[1]] and a[differ[1]] == b[differ[0]])
    short, long = sorted((a, b), key=len)
    return any(long[:i] + long[i + 1:] == short for i in range(len(long)))


def select_fields(raw: dict, config_class: type, sections: tuple[str, ...] | None, source: str) -> dict:
    """The part of a config mapping that `config_class` reads: its shared fields and the sections named in
    `sections` (None: all of its sections). A key that is no field of the class is another program's section
    when its value is a mapping, and skipped; a misspelt section (one edit from one of the class's own) and any
    other key raise a ConfigError."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: expected a mapping of config fields, got {type(raw).__name__}")
    fields = [f.name for f in dataclasses.fields(config_class)]
    own = section_fields(config_class)
    sections = own if sections is None else tuple(sections)
    other = sorted(k for k, v in raw.items() if k not in fields and isinstance(v, dict))
    misspelt = [(k, s) for k in other for s in own if one_edit_apart(k, s)]
    if misspelt:
        shown = ", ".join(f"{k!r} (did you mean {s!r}?)" for k, s in misspelt)
        raise ConfigError(f"{source}: unknown config section {shown}; {config_class.__name__} reads the sections "
                          f"{list(own)}")
    unknown = sorted(set(raw) - set(fields) - set(other))
    if unknown:
        raise ConfigError(f"{source}: unknown config keys {unknown}; allowed: {sorted(fields)}, and other "
                          f"programs' sections (mappings) are skipped")
    return {k: v for k, v in raw.items() if k in fields and (k in sections or k not in own)}


# Decoding. Command-line values stay the strings the user typed (`_Typed`) and are read by the field's type; YAML
# values arrive as YAML typed them. Nothing is coerced silently: "maybe" is not a boolean and 1.5 not an integer.
class _Typed(str):
    """A value as written on the command line."""


_TRUE, _FALSE = ("true", "yes", "1"), ("false", "no", "0")


class _YAMLLoader(yaml.SafeLoader):
    """YAML with booleans true/false only (any case): PyYAML's YAML 1.1 reads on/off/y/n as booleans too, which
    `_decode_bool` refuses; yes/no arrive as strings, which it accepts, and a string field keeps them as written."""


_YAMLLoader.yaml_implicit_resolvers = {
    first: [(tag, pattern) for tag, pattern in resolvers if tag != "tag:yaml.org,2002:bool"]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_YAMLLoader.add_implicit_resolver("tag:yaml.org,2002:bool", re.compile(r"^(?:true|false)$", re.IGNORECASE),
                                  list("tTfF"))


def read_yaml(text_or_stream):
    return yaml.load(text_or_stream, Loader=_YAMLLoader)  # a SafeLoader subclass: no arbitrary objects


def _where(value, source: str) -> str:
    return "command line" if isinstance(value, _Typed) else source


def _bad(name: str, value, expected: str, source: str) -> ConfigError:
    shown = str(value) if isinstance(value, _Typed) else value
    return ConfigError(f"{name}: expected {expected}, got {shown!r} ({_where(value, source)})")


def _decode_bool(name, value, source):
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    if isinstance(value, str) and value.strip().lower() in _TRUE + _FALSE:
        return value.strip().lower() in _TRUE
    raise _bad(name, value, "true or false (or yes/no, 1/0)", source)


def _decode_int(name, value, source):
    if isinstance(value, bool):
        raise _bad(name, value, "an integer", source)
    if isinstance(value, int):
        return value
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        return int(value)  # 1.0e6 in YAML
    if isinstance(value, str):
        try:
            return int(value.strip())
        except ValueError:
            pass
        try:
            number = float(value.strip())  # "1e6": PyYAML reads exponents without a dot as strings
        except ValueError:
            number = math.nan
        if math.isfinite(number) and number.is_integer():
            return int(number)
    raise _bad(name, value, "an integer", source)


def _decode_float(name, value, source):
    if isinstance(value, bool):
        raise _bad(name, value, "a number", source)
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value.strip())  # "1e-3" too, which PyYAML reads as a string
        except ValueError:
            pass
    raise _bad(name, value, "a number", source)


def _decode_str(name, value, source):
    if value is None:
        return ""
    if isinstance(value, _Typed):
        return "" if str(value) in ('""', "''") else str(value)
    if isinstance(value, str):
        return value
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return str(value)  # a threshold such as E_t: 0.5
    raise _bad(name, value, "a string (YAML reads yes/no/on/off as booleans: quote it)", source)


def _decode_list(name, value, item_type, source):
    if isinstance(value, _Typed):
        try:
            value = read_yaml(str(value))
        except yaml.YAMLError:
            raise _bad(name, value, "a list such as '[a, b]'", source) from None
        if value is None:
            value = []
        value = [_Typed(x) if isinstance(x, str) else x for x in value] if isinstance(value, list) else value
    if value is None:
        return []
    if not isinstance(value, list):
        raise _bad(name, value, "a list such as '[a, b]'", source)
    return [_decode_value(f"{name}[{i}]", x, item_type, source) for i, x in enumerate(value)]


def _decode_value(name, value, kind, source):
    if dataclasses.is_dataclass(kind):
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise _bad(name, value, f"a section (a mapping of {kind.__name__}'s fields)", source)
        return decode_dataclass(kind, value, source, prefix=f"{name}.")
    if typing.get_origin(kind) is list:
        return _decode_list(name, value, typing.get_args(kind)[0], source)
    decoders = {bool: _decode_bool, int: _decode_int, float: _decode_float, str: _decode_str}
    if kind not in decoders:
        raise TypeError(f"{name}: fields of type {kind} are not supported by offrl.config")
    return decoders[kind](name, value, source)


def decode_dataclass(cls: type, raw: dict, source: str, prefix: str = ""):
    """`cls` built from a nested mapping of raw values, every field checked against its type."""
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(raw) - set(names))
    if unknown:
        raise ConfigError(f"{source}: unknown config keys {[prefix + k for k in unknown]}; "
                          f"{prefix.rstrip('.') or cls.__name__} has {names}")
    values = {k: _decode_value(prefix + k, v, hints[k], source) for k, v in raw.items()}
    try:
        return cls(**values)
    except ValueError as error:  # a __post_init__ check
        raise ConfigError(str(error)) from error


# Checks of values, run by load_config on the decoded config (`validate_config`): each config dataclass may define
# `validate(self)`, which raises FieldError(field, message) with the field's own name; the error that reaches the
# user names it dotted ("<section>.batch_size must be at least 1, got 0").
class FieldError(ConfigError):
    def __init__(self, field: str, message: str):
        super().__init__(f"{field} {message}")
        self.field, self.message = field, message


def at_least(obj, name: str, low) -> None:
    value = getattr(obj, name)
    if not value >= low:
        raise FieldError(name, f"must be at least {low}, got {value!r}")


def in_range(obj, name: str, low, high, low_open: bool = False, high_open: bool = False) -> None:
    """low <= value <= high, with open ends where asked: "(0, 1]" is in_range(obj, name, 0, 1, low_open=True)."""
    value = getattr(obj, name)
    ok = (value > low if low_open else value >= low) and (value < high if high_open else value <= high)
    if not ok:
        interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise FieldError(name, f"must be in {interval}, got {value!r}")


def positive_finite(obj, *names: str) -> None:
    """Learning rates and other scales: finite and above 0."""
    for name in names:
        value = getattr(obj, name)
        if not (math.isfinite(value) and value > 0):
            raise FieldError(name, f"must be a finite number above 0, got {value!r}")


def one_of(obj, name: str, choices) -> None:
    value = getattr(obj, name)
    if value not in choices:
        raise FieldError(name, f"must be one of {', '.join(map(repr, choices))}, got {value!r}")


def check_td_learning(p, learning_rates: tuple[str, ...], width_fields: tuple[str, ...] = ("hidden_dim",
                                                                                            "num_layers")) -> None:
    """The checks every actor-critic's params share: finite positive learning rates, sizes of at least 1, gamma
    and the Polyak rate tau in (0, 1]."""
    positive_finite(p, *learning_rates)
    for name in (*width_fields, "batch_size"):
        at_least(p, name, 1)
    in_range(p, "gamma", 0, 1, low_open=True)
    in_range(p, "tau", 0, 1, low_open=True)


def validate_config(config, prefix: str = "") -> None:
    """Run every `validate()` of `config` and its sections, innermost first; a FieldError comes back dotted."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            validate_config(value, f"{prefix}{f.name}.")
    validate = getattr(config, "validate", None)
    if validate is not None:
        try:
            validate()
        except FieldError as error:
            raise ConfigError(f"{prefix}{error.field} {error.message}") from None


# The command line: pyrallis builds the options (one per field, dotted for sections, help from the field's
# comment); parsing is plain argparse with no abbreviations, and the values are decoded above.
class _Parser(pyrallis.argparsing.ArgumentParser):
    def __init__(self, config_class: type):
        super().__init__(config_class=config_class, allow_abbrev=False)
        # pyrallis's own --config_path would read a YAML file without this project's sections and checks:
        # --config replaces it.
        for action in [a for a in self._actions if a.dest == pyrallis.utils.CONFIG_ARG]:
            self._remove_action(action)
            for option in action.option_strings:
                self._option_string_actions.pop(option, None)
            for group in self._action_groups:
                if action in group._group_actions:
                    group._group_actions.remove(action)
        config = self.add_argument("--config", metavar="FILE", default=argparse.SUPPRESS,
                                   help="a YAML config: shared fields at the top, one section per algorithm "
                                        "(e.g. configs/hopper_medium.yaml); options given here override it")
        for actions in [self._actions] + [g._group_actions for g in self._action_groups if config in g._group_actions]:
            actions.remove(config)
            actions.insert(1 if actions is self._actions else min(1, len(actions)), config)  # after -h, --help
        self._make_sweep_repeatable()
        # "-1e-3" is a value, not an option (argparse's own pattern knows only "-1" and "-0.5").
        self._negative_number_matcher = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|nan)$")
        for action in self._actions:
            if action.help is not None and not action.help.strip():  # a field without a comment: its default
                action.help = "(default: %(default)s)"

    def _make_sweep_repeatable(self) -> None:
        """`--sweep` is given once per swept field: its values are appended, not replaced."""
        for action in [a for a in self._actions if a.dest == "sweep"]:
            action.__class__ = argparse._AppendAction
            action.default, action.metavar = [], "SECTION.FIELD=V1,V2,..."
            action.help = f"{action.help}; give it once per field"

    def parse_known_args(self, args=None, namespace=None):
        if not {"-h", "--help"} & set(args or ()):
            for action in self._actions:
                action.default = argparse.SUPPRESS  # only what was given
                action.type = None  # the string as typed: load_config decodes it by the field's type
        return argparse.ArgumentParser.parse_known_args(self, args, namespace)

    def error(self, message):
        raise ConfigError(f"command line: {message} (see --help)")


def _set_dotted(tree: dict, dotted: str, value, source: str) -> None:
    *parents, leaf = dotted.split(".")
    node = tree
    for i, key in enumerate(parents):
        node = node.setdefault(key, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{source}: {'.'.join(parents[:i + 1])} is not a section")
    node[leaf] = value


def load_config(config_class: type[C], sections: str | tuple[str, ...] | None = None, argv: list[str] | None = None,
                starts_run: bool = True) -> C:
    """Build `config_class` from `--config FILE` (or `--resume DIR`'s saved config) and command-line overrides,
    reading the shared fields and the named sections of the class (None: all of them; a section not named keeps
    its defaults); every value is decoded by its field's type and checked (`validate_config`) before anything
    runs. Raises ConfigError naming the field. With `starts_run` (a training script's config), a `run_name` whose
    folder holds a run already is refused here too (RunDirError), and `--resume DIR` must name a run of
    `config_class.algorithm` and may change only RESUME_OVERRIDES."""
    if sections is not None:
        sections = (sections,) if isinstance(sections, str) else tuple(sections)
        not_sections = sorted(set(sections) - set(section_fields(config_class)))
        if not_sections:
            raise TypeError(f"load_config: {not_sections} are no sections of {config_class.__name__} "
                            f"(its sections: {list(section_fields(config_class))})")
    argv = list(sys.argv[1:] if argv is None else argv)
    given = vars(_Parser(config_class).parse_args(argv))  # --help prints and exits here
    path, resume = given.pop("config", ""), given.pop("resume", "")
    if resume and path:
        raise ConfigError(f"--resume {resume} continues that run with its own config ({resume}/config.yaml); "
                          f"--config {path} cannot be combined with it (override single fields instead, e.g. "
                          f"--num_epochs N)")
    from offrl import run_dir  # here: run_dir reads this module

    if resume:
        run_dir.check_resumable(resume, config_class.algorithm if starts_run else "")
        path = os.path.join(resume, "config.yaml")
    raw = {}
    if path:
        if not os.path.exists(path):
            raise ConfigError(f"config file {path!r} not found")
        try:
            with open(path) as f:
                raw = read_yaml(f) or {}
        except yaml.YAMLError as error:
            raise ConfigError(f"{path}: not valid YAML ({' '.join(str(error).split())})") from None
    source = path or "defaults"
    tree = select_fields(raw, config_class, sections, source)
    if tree.get("resume") and not resume:
        raise ConfigError(f"{source}: resume is set in the file; continue a run with --resume DIR on the "
                          f"command line instead")
    tree.pop("resume", None)
    saved = copy.deepcopy(tree)
    for dotted, value in given.items():
        typed = [_Typed(v) for v in value] if isinstance(value, list) else _Typed(value)  # --sweep: a list
        _set_dotted(tree, dotted, typed, source)
    config = decode_dataclass(config_class, tree, source)
    if resume:
        check_resume_overrides(decode_dataclass(config_class, saved, source), config, resume)
        config = dataclasses.replace(config, resume=resume)
    validate_config(config)
    if config.sweep:
        from offrl.sweep import check_sweep  # here: offrl.sweep reads this module

        check_sweep(config)  # every setting of the grid validated as a plain config with its values
    if starts_run and config_class.algorithm:  # before any data are read or stage 1 trains
        folder = resume or config.output_dir
        reason = run_dir.unwritable(Path(folder))
        if reason:
            raise run_dir.RunDirError(f"{'--resume' if resume else 'output_dir'} {folder} cannot be written "
                                      f"({reason}); pass a writable --output_dir")
        if not resume and config.run_name:
            run_dir.new_run_folder(config, config_class.algorithm)
    return config


def flat_fields(config, prefix: str = "") -> dict:
    flat = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            flat.update(flat_fields(value, f"{prefix}{f.name}."))
        else:
            flat[prefix + f.name] = value
    return flat


def check_resume_overrides(saved, asked, resume: str) -> None:
    """`--resume` continues the run its folder holds: only RESUME_OVERRIDES and the config class's own
    `resume_overrides` may differ from its config.yaml."""
    before, after = flat_fields(saved), flat_fields(asked)
    may_change = RESUME_OVERRIDES + type(asked).resume_overrides
    changed = [k for k in after if k not in may_change and after[k] != before.get(k)]
    if changed:
        shown = ", ".join(f"{k} (the run has {before.get(k)!r}, asked {after[k]!r})" for k in changed)
        raise ConfigError(f"--resume {resume} continues that run as it was configured; it cannot change {shown}. "
                          f"On resume only {', '.join(may_change)} may change; start a new run (a new "
                          f"--run_name) for other settings")


def safe_name(text: str) -> str:
    """`text` as one folder-name component: every run of characters other than letters, digits, '.', '_' and '-'
    (a path separator, a colon, a space) becomes '_'."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_")


def dataset_name(dataset: str, dataset_path: str = "") -> str:
    """The dataset's id, safe as a folder name and a table row: a D4RL name as it is, a Minari id without its
    'minari:' and with '_' for '/' ("minari:probe/hopper-random-v0" -> "probe_hopper-random-v0"), or the stem of
    the file (or folder) when only a path is given."""
    if dataset:
        return safe_name(dataset.removeprefix("minari:"))
    if dataset_path:
        return safe_name(os.path.basename(os.path.normpath(dataset_path)).removesuffix(".hdf5"))
    return ""


def dataset_label(config: TrainConfig) -> str:
    """`dataset_name` of a config: what run folders, progress bars and plots call its dataset."""
    return dataset_name(config.dataset, config.dataset_path)
