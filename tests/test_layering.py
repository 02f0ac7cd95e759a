"""The package's layering, read from the source (ast), not from running it:

* each subpackage imports only the layers below it (LAYERS), and the module graph has no cycle;
* imports sit at module level, except inside the CLI's command functions (ssconv_jax/cli/);
* no private name (``_x``) is imported from another module.

Run ``python -m pytest tests/test_layering.py -q`` after moving code; the failure names the file,
the line and the rule.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "ssconv_jax"

#: layer -> the layers it may import (besides itself). The order of the document:
#: common, core, data < nn < models < metrics < training < pipelines < cli.
LAYERS = {
    "common": set(),
    "core": {"common"},
    "data": {"common"},
    "nn": {"common", "core"},
    "models": {"common", "core", "data", "nn"},
    "metrics": {"common", "core", "data"},
    "training": {"common", "core", "data", "metrics"},
    "pipelines": {"common", "core", "data", "nn", "models", "metrics", "training"},
    "cli": {"common", "core", "data", "nn", "models", "metrics", "training", "pipelines"},
}


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PKG.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


MODULES = _modules()


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None  # None: the top-level ssconv_jax/__init__.py


def _resolve(module: str, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".")
    is_pkg = MODULES[module].name == "__init__.py"
    base = base[: len(base) - node.level + (1 if is_pkg else 0)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(module: str):
    """(line, imported module, names, inside a function?) of every ssconv_jax import."""
    tree = ast.parse(MODULES[module].read_text())
    found = []

    def visit(node, in_function):
        for child in ast.iter_child_nodes(node):
            fn = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef))
            if isinstance(child, ast.Import):
                for a in child.names:
                    if a.name.startswith("ssconv_jax"):
                        found.append((child.lineno, a.name, [], fn))
            elif isinstance(child, ast.ImportFrom):
                target = _resolve(module, child)
                if target.startswith("ssconv_jax"):
                    names = [a.name for a in child.names]
                    # "from ssconv_jax.x import y" may import the submodule y
                    sub = [f"{target}.{n}" for n in names if f"{target}.{n}" in MODULES]
                    found.append((child.lineno, target, names, fn))
                    found.extend((child.lineno, s, [], fn) for s in sub)
            visit(child, fn)

    visit(tree, False)
    return found


def _rel(path: Path) -> str:
    try:
        return str(path.relative_to(ROOT))
    except ValueError:  # the planted module of test_the_checks_can_fail
        return str(path)


def _owner(target: str) -> str:
    """The module a dotted import target names (a module itself, or its package)."""
    while target and target not in MODULES:
        target = target.rsplit(".", 1)[0]
    return target


def test_every_layer_imports_only_layers_below_it():
    bad = []
    for module in MODULES:
        layer = _layer(module)
        if layer is None:
            continue
        assert layer in LAYERS, f"{module}: subpackage {layer!r} has no place in LAYERS"
        for line, target, _, _ in _imports(module):
            other = _layer(_owner(target))
            if other is None or other == layer:
                continue
            if other not in LAYERS[layer]:
                bad.append(f"{_rel(MODULES[module])}:{line}: {layer} imports {target} "
                           f"({other} is not below {layer})")
    assert not bad, "\n".join(bad)


def test_module_import_graph_has_no_cycle():
    graph = {m: {_owner(t) for _, t, _, _ in _imports(m)} - {m} for m in MODULES}
    state, stack = {}, []

    def dfs(m):
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if n.count(".") and MODULES[n].name == "__init__.py" and m.startswith(n + "."):
                continue  # a module importing its own package's __init__ is resolved by Python
            if state.get(n) == 1:
                cycle = stack[stack.index(n):] + [n]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if n not in state:
                dfs(n)
        stack.pop()
        state[m] = 2

    for m in MODULES:
        if m not in state:
            dfs(m)


def test_imports_are_at_module_level_outside_the_cli():
    bad = [f"{_rel(MODULES[m])}:{line}: import of {target} inside a function"
           for m in MODULES if _layer(m) != "cli"
           for line, target, _, inside in _imports(m) if inside]
    assert not bad, "\n".join(bad)


def test_no_private_name_crosses_a_module_border():
    bad = [f"{_rel(MODULES[m])}:{line}: imports private {n!r} from {target}"
           for m in MODULES for line, target, names, _ in _imports(m)
           for n in names if n.startswith("_") and not n.startswith("__")]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("rule", ["layer", "function"])
def test_the_checks_can_fail(tmp_path, monkeypatch, rule):
    """The rules above catch a violation planted in a copy of one module."""
    fake = tmp_path / "ssconv_jax" / "core" / "fake.py"
    fake.parent.mkdir(parents=True)
    body = ("from ssconv_jax.training.loop import train\n" if rule == "layer"
            else "def f():\n    from ssconv_jax.core.sparse import SparseTensor\n")
    fake.write_text(body)
    monkeypatch.setitem(globals(), "MODULES", {**MODULES, "ssconv_jax.core.fake": fake})
    check = (test_every_layer_imports_only_layers_below_it if rule == "layer"
             else test_imports_are_at_module_level_outside_the_cli)
    with pytest.raises(AssertionError, match="fake.py"):
        check()
