"""The command's persistent compilation cache (cli/__init__.py): where it points, and when it is
left alone. One fresh interpreter (the setting only counts before jax is imported; importing
the CLI does not import jax) runs every case."""

import os
import subprocess
import sys

SCRIPT = """
import os, sys
from ssconv_jax.cli import use_compilation_cache
assert "jax" not in sys.modules
KEY = "JAX_COMPILATION_CACHE_DIR"
def case(**env):
    os.environ.pop(KEY, None)
    os.environ.pop("SSCONV_JAX_NO_CACHE", None)
    os.environ.update(env)
    use_compilation_cache()
    print(os.environ.get(KEY, "<unset>"))
case()
case(SSCONV_JAX_NO_CACHE="1")
case(JAX_COMPILATION_CACHE_DIR="/elsewhere")
import jax
case()
"""


def test_the_cache_folder_and_when_it_is_left_alone(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path)
    res = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    default, off, given, jax_imported = res.stdout.split()
    assert default == os.path.join(str(tmp_path), "ssconv-jax", "xla")
    assert off == "<unset>" and given == "/elsewhere"
    assert jax_imported == "<unset>"  # in-process use after importing jax: not pretended
