"""Generate docs/api.md from the docstrings of the public API.

    python3 docs/gen_api.py          # rewrite docs/api.md
    python3 docs/gen_api.py --check  # exit 1 if docs/api.md is out of date

Public names: ``ssconv_jax``'s lazy exports (``_EXPORTS``), and for each module in ``MODULES``
its ``__all__`` or, without one, the functions and classes it defines whose names do not start
with ``_``. ``tests/test_docs.py`` checks that api.md is current and every name has a docstring.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import inspect
import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
API_FILE = HERE / "api.md"

#: (module, one-line description) in the order of the document.
MODULES = [
    ("ssconv_jax", "the functional core: sparse tensors, rulebooks, bases, convolution, norm, "
                   "gate, pooling, equivariance checks, pose geometry, training"),
    ("ssconv_jax.nn", "Flax (linen) modules"),
    ("ssconv_jax.models", "backbones, pose heads, the instance- and category-level pose networks"),
    ("ssconv_jax.training.parallel", "data parallelism over devices"),
    ("ssconv_jax.training.config", "training settings (TrainConfig) and the optimiser"),
    ("ssconv_jax.training.state", "train task, train state and the pure train_step"),
    ("ssconv_jax.training.loop", "the training loop (Trainer, train, Ctrl-C and non-finite handling)"),
    ("ssconv_jax.training.checkpoints", "orbax checkpoints of a train state"),
    ("ssconv_jax.training.run_files", "run folder files: config.json, log.jsonl, training.png"),
    ("ssconv_jax.training.recorder", "what one train call records in its run folder"),
    ("ssconv_jax.metrics.instance_eval", "model-agnostic pose evaluation"),
    ("ssconv_jax.metrics.pose", "pose metrics"),
    ("ssconv_jax.metrics.iou3d", "3D IoU of posed boxes: exact, axis-aligned, NOCS legacy, symmetric"),
    ("ssconv_jax.metrics.nocs_map", "NOCS-protocol evaluation: pose errors, matching, AP, mAP"),
    ("ssconv_jax.metrics.tracking", "tracking metrics (6-PACK protocol)"),
    ("ssconv_jax.pipelines.instance_task", "instance-level pose: batches, task, predictor"),
    ("ssconv_jax.pipelines.instance_run", "instance-level pose: run configs and commands"),
    ("ssconv_jax.pipelines.pose_views", "test-time view consensus of instance poses"),
    ("ssconv_jax.pipelines.pose_refine", "test-time ICP refinement of instance poses"),
    ("ssconv_jax.pipelines.category_task", "category-level pose + size: samples, batches, task, predictor"),
    ("ssconv_jax.pipelines.tracking_task", "category-level tracking (6-PACK protocol)"),
    ("ssconv_jax.pipelines.category_run", "category-level pose + size: run config and commands"),
    ("ssconv_jax.pipelines.tracking_run", "category-level tracking: run config and commands"),
    ("ssconv_jax.pipelines.scaffold", "the shared task scaffold: split, objects, batches, capacities"),
    ("ssconv_jax.pipelines.driver", "the shared run drivers: fit, demo, evaluation folders, Report"),
    ("ssconv_jax.pipelines.presets", "typed demo presets"),
    ("ssconv_jax.pipelines.registry", "the task registry the CLI reads"),
    ("ssconv_jax.data.readers.nocs", "NOCS (REAL275 / CAMERA) reader"),
    ("ssconv_jax.data.synth.nocs_scenes", "synthetic NOCS scenes and videos"),
    ("ssconv_jax.data.synth.bop_scenes", "synthetic RGB-D frames in the BOP layout"),
    ("ssconv_jax.data.readers.bop", "BOP dataset reader"),
    ("ssconv_jax.data.readers.linemod", "DenseFusion LineMOD reader"),
    ("ssconv_jax.data.readers.layout", "which layout a dataset root holds (BOP, DenseFusion) and its reader"),
    ("ssconv_jax.data.sample", "object samples and back-projection"),
    ("ssconv_jax.data.batching", "fixed-size point sets and batches"),
    ("ssconv_jax.data.io.inputs", "cloud files, RGB-D clouds, pose JSON"),
    ("ssconv_jax.data.synth.meshes", "the procedural object library"),
    ("ssconv_jax.data.synth.user_models", "a user's own BOP models for the scene writer"),
]


def public_names(module_name: str) -> list[str]:
    """The documented names of one module (see the module docstring)."""
    module = importlib.import_module(module_name)
    if module_name == "ssconv_jax":
        return sorted(module._EXPORTS)
    names = getattr(module, "__all__", None)
    if names is None:
        names = [n for n, v in vars(module).items()
                 if not n.startswith("_") and (inspect.isfunction(v) or inspect.isclass(v))
                 and getattr(v, "__module__", None) == module_name]
    return sorted(names)


def resolve(module_name: str, name: str):
    """The object a public name stands for. Top-level exports are looked up in their defining
    module: ``ssconv_jax.core.point_voxel`` is also a submodule, which shadows the lazily exported
    function of that name once ``import ssconv_jax.core.point_voxel`` has run."""
    if module_name == "ssconv_jax":
        top = importlib.import_module("ssconv_jax")
        return getattr(importlib.import_module(f"ssconv_jax.{top._EXPORTS[name]}"), name)
    return getattr(importlib.import_module(module_name), name)


def _clean(text: str) -> str:
    return re.sub(r" at 0x[0-9a-f]+", "", text)  # reprs of default objects carry addresses


def signature(obj) -> str:
    """``(args) -> ret`` of a function or class; Flax modules without ``parent`` / ``name``."""
    if not callable(obj):
        return ""
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return ""
    if inspect.isclass(obj):
        params = [p for n, p in sig.parameters.items() if n not in ("parent", "name")]
        sig = sig.replace(parameters=params, return_annotation=inspect.Signature.empty)
    return _clean(str(sig))


def kind(obj) -> str:
    if inspect.isclass(obj):
        if issubclass(obj, BaseException):
            return "exception"
        return "dataclass" if dataclasses.is_dataclass(obj) else "class"
    if callable(obj):
        return "function"
    return "constant"


def docstring(obj) -> str | None:
    """The object's own docstring (a constant's is its type's, which is not its own: None)."""
    if not (inspect.isclass(obj) or inspect.isroutine(obj) or callable(obj)):
        return None
    doc = inspect.getdoc(obj)
    if inspect.isclass(obj) and doc is not None and dataclasses.is_dataclass(obj):
        if doc.startswith(obj.__name__ + "("):  # the auto-generated dataclass docstring
            return None
    return doc


def entry(module_name: str, name: str) -> tuple[str, str | None]:
    obj = resolve(module_name, name)
    where = getattr(obj, "__module__", module_name) if inspect.isclass(obj) or callable(obj) else module_name
    head = f"### `{name}{signature(obj)}`\n\n*{kind(obj)}*" + (
        f", defined in `{where}`" if where != module_name else "")
    if kind(obj) == "constant":
        value = _clean(repr(obj))
        summary = value if len(value) <= 300 else f"{type(obj).__name__} with {len(obj)} entries: " + \
            ", ".join(map(repr, list(obj)[:12]))
        return head + f"\n\n```text\n{summary}\n```\n", "constant"
    doc = docstring(obj)
    body = f"\n\n```text\n{doc}\n```\n" if doc else "\n\n(no docstring)\n"
    return head + body, doc


def render() -> str:
    out = ["# API reference", "",
           "Generated from the docstrings by `python3 docs/gen_api.py` (do not edit by hand; "
           "`tests/test_docs.py` checks that it is current). Shapes use the docstrings' "
           "conventions: `(B, N, 3)` etc., metres, OpenCV camera frame (see "
           "[conventions](conventions.md)).", "", "Modules:", ""]
    for module_name, what in MODULES:
        anchor = module_name.replace(".", "")
        out.append(f"- [`{module_name}`](#{anchor}): {what}")
    out.append("")
    top = importlib.import_module("ssconv_jax")
    for module_name, what in MODULES:
        out += [f"## {module_name}", "", f"{what[0].upper()}{what[1:]}.", ""]
        names = public_names(module_name)
        if module_name != "ssconv_jax":  # document each object once: at the top level if exported
            shared = [n for n in names
                      if n in top._EXPORTS and resolve("ssconv_jax", n) is resolve(module_name, n)]
            names = [n for n in names if n not in shared]
            if shared:
                out += ["Also here, documented under [`ssconv_jax`](#ssconv_jax): "
                        + ", ".join(f"`{n}`" for n in shared) + ".", ""]
        for name in names:
            text, _ = entry(module_name, name)
            out += [text]
    return "\n".join(out).rstrip() + "\n"


def missing_docstrings() -> list[str]:
    """``module.name`` of every documented function or class without a docstring."""
    missing = []
    for module_name, _ in MODULES:
        for name in public_names(module_name):
            _, doc = entry(module_name, name)
            if not doc:
                missing.append(f"{module_name}.{name}")
    return missing


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only compare with docs/api.md")
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        if not API_FILE.exists() or API_FILE.read_text() != text:
            print("docs/api.md is out of date: run python3 docs/gen_api.py")
            return 1
        return 0
    API_FILE.write_text(text)
    print(f"wrote {API_FILE}")
    missing = missing_docstrings()
    if missing:
        print("no docstring:", ", ".join(missing))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(HERE.parent))
    sys.exit(main())
