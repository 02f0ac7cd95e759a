"""The command keeps freed host memory for reuse (cli/__init__.py: ``use_retained_host_memory``,
common/host_memory.py) unless opted out or jax is imported already. Each case is a fresh
interpreter: the malloc settings are process-wide and one-way."""

import os
import subprocess
import sys

import pytest

from ssconv_jax.common import host_memory

pytestmark = pytest.mark.skipif(host_memory._glibc() is None, reason="needs glibc's malloc")

SCRIPT = """
import sys
from ssconv_jax.cli import main
from ssconv_jax.common.host_memory import host_memory_policy
if sys.argv[1] == "jax-first":
    import jax  # noqa: F401 (an in-process caller that has its own allocator settings)
try:
    main(["--version"])
except SystemExit as exc:  # argparse's exit after printing the version
    assert exc.code in (0, None)
print(host_memory_policy())
"""


def policy_after_main(case, **env):
    full = {k: v for k, v in os.environ.items() if k != host_memory.SYSTEM_MALLOC_ENV}
    full.update(env)
    res = subprocess.run([sys.executable, "-c", SCRIPT, case], env=full, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return res.stdout.split()[-1]  # after the version line


def test_the_command_retains_host_memory_unless_opted_out_or_jax_came_first():
    assert policy_after_main("plain") == "retained"
    assert policy_after_main("plain", **{host_memory.SYSTEM_MALLOC_ENV: "1"}) == "system"
    assert policy_after_main("jax-first") == "system"
