"""What every script's `if __name__ == "__main__":` runs: expected errors as one line, without a traceback.

An expected error is one the user can act on from its message alone: a config (offrl.config.ConfigError), a
dataset (offrl.datasets.DatasetError), a run folder or checkpoint (offrl.run_dir.RunDirError), a world-model cache
entry or folder (world_model.cache.CacheError), a run that diverged (offrl.training.TrainingDiverged). They derive
from `ExpectedError`; `run_main` prints "error: <message>" to stderr and exits with status 2 (a config) or 1 (the
others). Anything else is a bug and keeps its traceback, and OFFRL_DEBUG=1 keeps it for expected errors too.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
from collections.abc import Callable

DEBUG_VARIABLE = "OFFRL_DEBUG"


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The module docstring as written, and every option's default in --help (unless its help names it)."""

    @staticmethod
    def _has_default(action) -> bool:
        return action.default is not None and action.default is not False  # no "(default: None)" on every flag

    def _format_action(self, action):
        if action.help is None and action.option_strings and self._has_default(action):
            action = copy.copy(action)
            action.help = "default: %(default)s"
        return super()._format_action(action)

    def _get_help_string(self, action):
        if not self._has_default(action) or "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


class ExpectedError(Exception):
    """An error whose message says what is wrong and what to do: shown as one line by `run_main`."""

    exit_code = 1


def run_main(main: Callable, argv: list[str] | None = None) -> None:
    """Run `main(argv)`; an ExpectedError becomes one line on stderr and a non-zero exit."""
    try:
        main(argv)
    except ExpectedError as error:
        if os.environ.get(DEBUG_VARIABLE, "") not in ("", "0"):
            raise
        message = " ".join(str(error).split("\n"))
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(error.exit_code) from None
