"""The one JSON policy of the package: strict JSON (RFC 8259) everywhere we write.

* numpy scalars and arrays become numbers and lists, paths strings, tuples lists;
* dict keys become strings (JSON has no other keys); :func:`int_keys` turns them back;
* **non-finite floats (NaN, +-inf) are written as null** — never as the non-standard ``NaN`` /
  ``Infinity`` tokens that other tools refuse; readers treat null where a number is expected
  as "undefined" (e.g. an AP of a class without ground truth);
* files are written atomically (temporary file + rename), so an interrupted write never leaves
  half a file behind.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["dumps", "int_keys", "jsonable", "write_json"]


def jsonable(value: Any) -> Any:
    """``value`` as plain JSON types under the policy above."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if hasattr(value, "__array__") and hasattr(value, "shape"):  # jax arrays
        return jsonable(np.asarray(value))
    if value is None or isinstance(value, str):
        return value
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def dumps(value: Any, indent: int | None = 2) -> str:
    return json.dumps(jsonable(value), indent=indent, allow_nan=False)


def write_json(path, value: Any, indent: int | None = 2) -> Path:
    """Write ``value`` to ``path`` atomically (parent folders created); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(dumps(value, indent) + "\n")
    os.replace(tmp, path)
    return path


def int_keys(mapping: dict) -> dict:
    """``{"1": v, ...}`` (as JSON stores int keys) -> ``{1: v, ...}``."""
    return {int(k): v for k, v in mapping.items()}
