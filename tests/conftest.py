import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("WANDB_MODE", "disabled")
# The tests' programs are tiny, so compiling them is most of the suite's time, and on the CPU most of a compile is
# LLVM's optimisation of the generated code. Level 0 compiles several times faster, and XLA's older loop emitters
# (`--xla_cpu_use_fusion_emitters=false`) compile these programs faster than its MLIR fusion emitters.
# Both round some operations differently from the defaults (trained parameters differ in the last bits, which
# training amplifies), so the tests compare runs of this process with each other and with float64 references,
# never with numbers from a run at the default flags.
CPU_COMPILE_FLAGS = ("--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true "
                     "--xla_cpu_use_fusion_emitters=false")
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {CPU_COMPILE_FLAGS}".strip()

# One persistent compilation cache for the whole run, shared by the xdist workers (they inherit the variable from
# the controller, which made the folder): many tests compile the same programs from fresh closures (a run and its
# resumed twin, the same tiny networks in several files), and JAX's in-memory cache misses those. JAX keys each
# entry by the program's HLO, the JAX version and the flags, so a hit is the executable a fresh compile would give.
_COMPILATION_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _COMPILATION_CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="offrl-tests-jax-cache-")
# Every program, however quick to compile: at the flags above most compile in well under JAX's default floor of 1 s.
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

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
