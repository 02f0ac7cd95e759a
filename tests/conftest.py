import os
import shutil
import tempfile

import pytest

# One persistent XLA compilation cache per test run, shared by the xdist workers and by the
# subprocesses the tests start (CLI runs, notebooks, the docs guide): a test suite compiles the
# same tiny networks many times (an interrupted run and its resume, the same config in several
# tests), and a hit skips the compilation, which dominates at these shapes. The cache is keyed by
# the computation itself, so a hit runs the identical executable. Set before jax is imported;
# the process that made the folder removes it at the end.
_OWN_CACHE = None
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _OWN_CACHE = tempfile.mkdtemp(prefix="ssconv_jax_test_xla_cache_")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")


# Compilation is most of this suite's time (many tiny networks, each run a few times), and
# XLA's backend (LLVM) optimisation is most of a compilation, so the tests compile with it off:
# the same computations, less optimised machine code. XLA_FLAGS that set the level win (e.g.
# --xla_backend_optimization_level=3 tests the code as users run it); subprocesses inherit it.
_FLAGS = os.environ.get("XLA_FLAGS", "")
if "xla_backend_optimization_level" not in _FLAGS:
    os.environ["XLA_FLAGS"] = f"{_FLAGS} --xla_backend_optimization_level=0".strip()


def pytest_unconfigure(config):
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run tests marked slow")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
