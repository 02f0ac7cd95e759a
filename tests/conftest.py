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
# the same computations, less optimised machine code. The fusions are emitted by XLA:CPU's
# elemental emitter instead of its MLIR fusion emitters, which compile slower (with the
# elemental one the models' and layers' tests took 82 % of the CPU time and passed alike).
# XLA_FLAGS that set either win (README: how to test the code as users run it); subprocesses
# inherit them.
_TEST_XLA_FLAGS = {"xla_backend_optimization_level": "0", "xla_cpu_use_fusion_emitters": "false"}
_FLAGS = os.environ.get("XLA_FLAGS", "")
os.environ["XLA_FLAGS"] = " ".join(
    [_FLAGS] + [f"--{k}={v}" for k, v in _TEST_XLA_FLAGS.items() if k not in _FLAGS]).strip()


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
