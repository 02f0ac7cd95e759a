"""docs/: the API reference is current and complete, links resolve, module paths named in the
docs exist, the backbone guide's code runs, and the README links every notebook and document."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
DOC_FILES = ["architecture.md", "conventions.md", "api.md", "adding_a_backbone.md", "gpu.md"]
NOTEBOOKS = ["01_steerable_kernels.ipynb", "02_sparse_tensors_rulebooks.ipynb", "03_instance_pose.ipynb"]


def _gen_api():
    spec = importlib.util.spec_from_file_location("gen_api", DOCS / "gen_api.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_api_reference_is_current():
    expected = _gen_api().render()
    assert str(ROOT) not in expected  # nothing machine-specific (module reprs carry paths)
    assert (DOCS / "api.md").read_text() == expected, "docs/api.md is stale: run python3 docs/gen_api.py"


def test_every_public_name_has_a_docstring():
    gen = _gen_api()
    assert gen.missing_docstrings() == []
    # the walk covers the lazy top-level exports and the sub-packages' public names
    names = {n for m, _ in gen.MODULES for n in gen.public_names(m)}
    import ssconv_jax
    import ssconv_jax.nn

    assert set(ssconv_jax._EXPORTS) <= names and set(ssconv_jax.nn.__all__) <= names
    assert {"make_mesh", "shard_batch", "InstancePoseNet", "generate_bop_dataset", "add_error"} <= names


def _links(path: Path) -> list[str]:
    return re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", path.read_text())


def test_readme_links_every_notebook_and_document():
    links = set(_links(ROOT / "README.md"))
    for name in DOC_FILES:
        assert f"docs/{name}" in links, f"README does not link docs/{name}"
    for name in NOTEBOOKS:
        assert f"notebooks/{name}" in links, f"README does not link notebooks/{name}"


def test_ci_runs_exactly_the_readmes_test_command_in_a_venv():
    text = (ROOT / "README.md").read_text()
    commands = [line.strip() for line in text.splitlines()
                if line.strip().startswith("python3 -m venv .venv") and "pytest" in line]
    assert len(commands) == 1, commands  # the README's one test command
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if "pytest" in line and not line.lstrip().startswith("#")]
    assert ci == commands, (ci, commands)
    # it makes and uses a venv (PEP 668: no pip install into a stock system Python)
    assert ". .venv/bin/activate" in commands[0] and "pytest -q -n 2" in commands[0]


@pytest.mark.parametrize("name", ["README.md"] + [f"docs/{n}" for n in DOC_FILES])
def test_relative_links_and_module_paths_exist(name):
    path = ROOT / name
    for link in _links(path):
        if "://" in link:
            continue
        assert (path.parent / link).exists(), f"{name}: broken link {link}"
    # every ssconv_jax/... file or folder named in the text exists (facts checked against code)
    for ref in set(re.findall(r"ssconv_jax/[\w/]+(?:\.py)?", path.read_text())):
        if "*" in ref:
            continue
        assert (ROOT / ref).exists(), f"{name}: names {ref}, which does not exist"


@pytest.mark.slow  # ~30 s of compile; custom BackboneSpecs are tested in tests/models too
def test_adding_a_backbone_guide_runs():
    """The guide's python blocks, in order, in a fresh process (it registers a backbone name)."""
    blocks = re.findall(r"```python\n(.*?)```", (DOCS / "adding_a_backbone.md").read_text(), re.S)
    assert len(blocks) >= 4
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    env.pop("XLA_FLAGS", None)
    proc = subprocess.run([sys.executable, "-c", "\n\n".join(blocks)], env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "24 grid rotations: max relative error" in proc.stdout
    assert "R (2, 3, 3) t (2, 3) overflow [False False]" in proc.stdout


def test_the_readmes_example_run_config_loads():
    """The README's YAML example is a valid instance run config (keys and values checked by
    the config loader), so it cannot drift from the code."""
    import yaml

    from ssconv_jax.pipelines.instance_run import InstanceRunConfig

    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```yaml\n(.*?)```", text, re.S)
    assert len(blocks) == 1, len(blocks)
    cfg = InstanceRunConfig.from_dict(yaml.safe_load(blocks[0]))
    assert cfg.train.decay_steps == 3000 and cfg.refine is None
