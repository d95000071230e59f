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

import h5py
import numpy as np
import pytest

from offrl.collect import collect


def write_d4rl(path, **arrays):
    """An hdf5 file with the given top-level arrays (and nothing else)."""
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            f.create_dataset(key, data=value)
    return str(path)


def hopper_arrays(n: int, dtype=np.float32, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "observations": rng.standard_normal((n, 11)).astype(dtype),
        "actions": rng.uniform(-1, 1, (n, 3)).astype(dtype),
        "rewards": rng.standard_normal(n).astype(dtype),
        "terminals": np.zeros(n, bool),
        "timeouts": np.zeros(n, bool),
    }


def random_transitions(n: int, obs_dim: int, act_dim: int, seed: int = 0):
    """A fixed batch of random transitions (about 30 % terminal) for loss tests against hand computations."""
    from offrl.datasets import Transitions

    rng = np.random.default_rng(seed)
    return Transitions(rng.standard_normal((n, obs_dim)).astype(np.float32),
                       rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
                       rng.standard_normal(n).astype(np.float32),
                       rng.standard_normal((n, obs_dim)).astype(np.float32),
                       rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
                       (rng.random(n) < 0.3).astype(np.float32))


@pytest.fixture(scope="session")
def hopper_random_file(tmp_path_factory):
    """A small real hopper dataset made by the project's collector."""
    path = tmp_path_factory.mktemp("data") / "hopper_random.hdf5"
    collect("hopper", "random", 3000, str(path), seed=0)
    return str(path)


def pytest_unconfigure(config):
    if _COMPILATION_CACHE:  # set only in the process that made the folder: workers inherit the variable
        shutil.rmtree(_COMPILATION_CACHE, ignore_errors=True)
