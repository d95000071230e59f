"""The algorithms the lab knows, one entry each in the paper's column order: adding an algorithm to the tables and
the planner is adding its entry here (and its script in `algorithms/`).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass


class UnknownAlgorithm(ValueError):
    """A name that no entry of the registry has."""


@dataclass(frozen=True)
class Ablation:
    field: str  # a field of the algorithm's config, dotted ("morebrac.use_vae")
    slug: str  # how a planned run is named: <algorithm>-<slug>-<dataset>
    label: str  # how the tables name the variant
    value: bool | str = False  # what the variant sets it to (a switch: false)

    def is_off(self, flat_config: dict) -> bool:
        """Whether a run's flattened config is this variant's."""
        return flat_config.get(self.field) == self.value

    def argv(self) -> list[str]:
        value = self.value if isinstance(self.value, str) else str(self.value).lower()
        return [f"--{self.field}", value]


@dataclass(frozen=True)
class Algorithm:
    name: str  # as run.json and the config class's `algorithm` ClassVar spell it
    display: str  # column and legend name
    script: str  # the training script, relative to the repository root
    config: str  # its config class, "module:Class"
    sections: tuple[str, ...]  # the config sections it reads (the dataclass fields of its config class)
    ablations: tuple[Ablation, ...] = ()

    def config_class(self) -> type:
        """The config class, imported now (importing it imports the algorithm and JAX)."""
        module, _, name = self.config.partition(":")
        return getattr(importlib.import_module(module), name)


_MOREBRAC_ABLATIONS = (
    Ablation("morebrac.use_vae", "no_vae", "w/o VAE"),
    Ablation("morebrac.use_mc_dropout", "no_mc_dropout", "w/o MC dropout"),
    Ablation("morebrac.use_sensitivity", "no_sensitivity", "w/o sensitivity"),
    Ablation("morebrac.use_reward_penalty", "no_reward_penalty", "w/o reward penalty"),
    Ablation("morebrac.use_prb", "no_prb", "w/o PRB"),
    Ablation("morebrac.hybrid_sampling", "no_hybrid_sampling", "w/o hybrid sampling"),
    # Synthesis from real windows (MBPO-style branches) instead of trajectories from reset states.
    Ablation("morebrac.rollout_start", "window_rollouts", "window rollouts", value="window"),
)

ALGORITHMS: tuple[Algorithm, ...] = (
    Algorithm("td3_bc", "TD3+BC", "algorithms/td3_bc.py", "algorithms.td3_bc:TD3BCConfig", ("td3_bc",)),
    Algorithm("iql", "IQL", "algorithms/iql.py", "algorithms.iql:IQLConfig", ("iql",)),
    Algorithm("more", "MORE", "algorithms/more.py", "algorithms.more:MOREConfig", ("td3_bc", "more", "world_model")),
    Algorithm("sac_rnd", "SAC-RND", "algorithms/sac_rnd.py", "algorithms.sac_rnd:SACRNDConfig", ("sac_rnd",)),
    Algorithm("rebrac", "ReBRAC", "algorithms/rebrac.py", "algorithms.rebrac:ReBRACConfig", ("rebrac",)),
    Algorithm("morebrac", "MoReBRAC", "algorithms/morebrac.py", "algorithms.morebrac:MoReBRACConfig",
              ("rebrac", "morebrac", "world_model"), _MOREBRAC_ABLATIONS),
)
NAMES: tuple[str, ...] = tuple(a.name for a in ALGORITHMS)
_BY_NAME = {a.name: a for a in ALGORITHMS}


def get(name: str) -> Algorithm:
    try:
        return _BY_NAME[name]
    except KeyError:
        known = ", ".join(NAMES)
        raise UnknownAlgorithm(f"no algorithm {name!r} in experiments/registry.py (known: {known})") from None


def display(name: str) -> str:
    """The display name of a registered algorithm; an unknown name as it is."""
    return _BY_NAME[name].display if name in _BY_NAME else name


def ablations(name: str) -> tuple[Ablation, ...]:
    """The ablation flags of a registered algorithm; () for others."""
    return _BY_NAME[name].ablations if name in _BY_NAME else ()


def order(name: str) -> int:
    """Position in the paper's column order; unregistered names after every registered one."""
    return NAMES.index(name) if name in _BY_NAME else len(NAMES)
