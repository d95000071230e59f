import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("WANDB_MODE", "disabled")

# One persistent compilation cache for the whole run, shared by the xdist workers (they inherit the variable from
# the controller, which made the folder): many tests compile the same programs from fresh closures (a run and its
# resumed twin, the same tiny networks in several files), and JAX's in-memory cache misses those. JAX keys each
# entry by the program's HLO, the JAX version and the flags, so a hit is the executable a fresh compile would give.
_COMPILATION_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _COMPILATION_CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="offrl-tests-jax-cache-")

import pytest

from offrl.collect import collect


@pytest.fixture(scope="session")
def hopper_random_file(tmp_path_factory):
    """A small real hopper dataset made by the project's collector."""
    path = tmp_path_factory.mktemp("data") / "hopper_random.hdf5"
    collect("hopper", "random", 3000, str(path), seed=0)
    return str(path)


def pytest_unconfigure(config):
    if _COMPILATION_CACHE:  # set only in the process that made the folder: workers inherit the variable
        shutil.rmtree(_COMPILATION_CACHE, ignore_errors=True)
