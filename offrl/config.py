"""Configuration: one YAML file per dataset, shared fields at the top and one section per algorithm.

    dataset: walker2d-medium-v2
    rebrac:   {actor_bc_coef: 0.05, critic_bc_coef: 0.1}
    morebrac: {...}

An algorithm reads the shared fields and its own section; the sections of other algorithms are skipped, and any
other key is an error. Every field can be overridden on the command line (`--num_seeds 5`,
`--rebrac.actor_bc_coef 0.1`), parsed by pyrallis against the algorithm's config dataclass.
"""

import dataclasses
import functools
import os
import sys
import tempfile
from dataclasses import dataclass
from typing import TypeVar

import pyrallis
import pyrallis.wrappers.docstring
import pyrallis.wrappers.field_wrapper
import yaml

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

# Sections that algorithms of this project read from the shared per-dataset files.
ALGORITHM_SECTIONS = ("rebrac", "morebrac", "world_model", "td3_bc", "iql", "sac_rnd", "more")


@dataclass
class TrainConfig:
    """Fields every algorithm shares: data, seeds, schedule, evaluation and outputs."""

    dataset: str = ""  # D4RL name such as hopper-medium-v2, or "minari:<id>" for a local Minari dataset
    dataset_path: str = ""  # any D4RL-format hdf5 file or Minari folder; overrides the name's location
    env: str = ""  # hopper | halfcheetah | walker2d; empty: from the dataset name or file metadata
    seed: int = 0  # seeds seed, seed + 1, ..., seed + num_seeds - 1 are trained
    num_seeds: int = 1  # independent seeds trained together in one vmapped program
    num_devices: int = 0  # devices the seeds are split over (0: the most that split num_seeds evenly)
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


class ConfigError(ValueError):
    pass


C = TypeVar("C", bound=TrainConfig)


def _pop_flag(argv: list[str], flag: str) -> str:
    for i, arg in enumerate(argv):
        if arg == flag and i + 1 < len(argv):
            value = argv[i + 1]
            del argv[i : i + 2]
            return value
        if arg.startswith(flag + "="):
            del argv[i]
            return arg.split("=", 1)[1]
    return ""


def select_fields(raw: dict, config_class: type, sections: tuple[str, ...], source: str) -> dict:
    """The part of a config mapping that `config_class` reads; unknown keys raise a ConfigError."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: expected a mapping of config fields, got {type(raw).__name__}")
    fields = {f.name for f in dataclasses.fields(config_class)}
    unknown = sorted(set(raw) - fields - set(ALGORITHM_SECTIONS))
    if unknown:
        raise ConfigError(f"{source}: unknown config keys {unknown}; allowed: {sorted(fields)} and the "
                          f"algorithm sections {list(ALGORITHM_SECTIONS)}")
    return {k: v for k, v in raw.items() if k in fields and (k in sections or k not in ALGORITHM_SECTIONS)}


def load_config(config_class: type[C], sections: str | tuple[str, ...], argv: list[str] | None = None) -> C:
    """Build `config_class` from `--config FILE` (or `--resume DIR`'s saved config) and command-line overrides,
    reading the shared fields and the named algorithm sections."""
    sections = (sections,) if isinstance(sections, str) else tuple(sections)
    argv = list(sys.argv[1:] if argv is None else argv)
    argv = ['""' if arg == "" else arg for arg in argv]  # pyrallis reads a bare empty value as the string "None"
    path = _pop_flag(argv, "--config")
    resume = _pop_flag(argv, "--resume")
    if resume:
        path = os.path.join(resume, "config.yaml")
        if not os.path.exists(path):
            raise ConfigError(f"--resume {resume}: no config.yaml there; is it a run folder of this project?")
    raw = {}
    if path:
        if not os.path.exists(path):
            raise ConfigError(f"config file {path!r} not found")
        with open(path) as f:
            raw = yaml.safe_load(f) or {}
    selected = select_fields(raw, config_class, sections, path or "defaults")
    with tempfile.NamedTemporaryFile("w", suffix=".yaml", delete=False) as f:
        yaml.safe_dump(selected, f)
    try:
        config = pyrallis.parse(config_class=config_class, config_path=f.name, args=argv)
    except Exception as error:  # pyrallis raises bare Exceptions for unknown fields
        raise ConfigError(f"{path or 'command line'}: {error}") from error
    finally:
        os.unlink(f.name)
    if resume:
        config = dataclasses.replace(config, resume=resume)
    return config


def dataset_label(config: TrainConfig) -> str:
    """The dataset's name, or the file's stem when only a path is given."""
    return config.dataset or os.path.basename(os.path.normpath(config.dataset_path)).removesuffix(".hdf5")
