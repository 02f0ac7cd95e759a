"""The installed ``ssconv-jax`` script (``ssconv_jax.cli.console_main``): it restarts itself once
with huge pages for XLA's buffers before running the command, and keeps glibc's defaults when
asked to."""

import os
import subprocess
import sys
from importlib.metadata import entry_points

import pytest

from ssconv_jax.common import host_memory

# prints, at exit, the tunables of the process that ran the command
CODE = ("import atexit, os; atexit.register(lambda: print('tunables', repr(os.environ.get("
        "'GLIBC_TUNABLES', '')))); from ssconv_jax.cli import console_main; console_main()")


def run(**env):
    full = {k: v for k, v in os.environ.items()
            if k not in ("GLIBC_TUNABLES", host_memory.SYSTEM_MALLOC_ENV, host_memory._RESTARTED)}
    full.update(env)
    res = subprocess.run([sys.executable, "-c", CODE, "--version"], env=full, capture_output=True,
                         text=True, timeout=60)
    return res.returncode, res.stdout


def test_the_installed_script_is_console_main():
    (script,) = entry_points(group="console_scripts", name="ssconv-jax")
    assert script.value == "ssconv_jax.cli:console_main"


@pytest.mark.skipif(not host_memory.hugepages_available(),
                    reason="needs glibc >= 2.35 and THP mode madvise")
def test_console_main_restarts_once_with_hugepages():
    code, out = run()
    assert code == 0 and out.startswith("ssconv-jax "), out  # the command ran, once
    assert out.count("ssconv-jax ") == 1
    assert "tunables 'glibc.malloc.hugetlb=1'" in out
    code, out = run(**{host_memory.SYSTEM_MALLOC_ENV: "1"})
    assert code == 0 and "tunables ''" in out
