"""The notebooks: committed without outputs, in sync with their generator, and each runs top to
bottom without an error (executed with nbclient in a fresh Jupyter kernel)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat", reason="pip install -e '.[test]' (nbformat, nbclient, ipykernel)")

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
NOTEBOOKS = ["01_steerable_kernels.ipynb", "02_sparse_tensors_rulebooks.ipynb", "03_instance_pose.ipynb"]
CELL_TIMEOUT_S = 300


def test_committed_notebooks_have_no_outputs_and_match_the_generator():
    assert sorted(p.name for p in NOTEBOOK_DIR.glob("*.ipynb")) == sorted(NOTEBOOKS)
    for name in NOTEBOOKS:
        nb = nbformat.read(NOTEBOOK_DIR / name, as_version=4)
        nbformat.validate(nb)
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert code, name
        for cell in code:
            assert cell.outputs == [] and cell.execution_count is None, f"{name}: outputs not cleared"
    proc = subprocess.run([sys.executable, str(NOTEBOOK_DIR / "make_notebooks.py"), "--check"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


# the notebooks run with --runslow (the pose notebook ~36 s, the two core notebooks, whose code
# tests/core and tests/nn test directly, ~25 s each), which keeps the default run under 5 minutes;
# test_committed_notebooks_have_no_outputs_and_match_the_generator runs by default
@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) for n in NOTEBOOKS])
def test_notebook_runs_top_to_bottom(name, tmp_path):
    from nbclient import NotebookClient

    nb = nbformat.read(NOTEBOOK_DIR / name, as_version=4)
    # the kernel is a fresh process: the library must import from this checkout, and the
    # notebooks must run as a user runs them (any working directory, one CPU device)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
               MPLBACKEND="module://matplotlib_inline.backend_inline", JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    client = NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}})
    client.execute(env=env)  # raises CellExecutionError naming the failing cell
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    # every figure was drawn (the plots are the point of the notebooks)
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if o.output_type == "display_data" and "image/png" in o.get("data", {})]
    assert len(images) >= 1, f"{name}: no figure rendered"
