"""Parameters-only export of a run: one msgpack file with what inference needs and nothing else.

An exported file holds the network's variables (``params`` and ``batch_stats``) and the run's
``config.json`` content (the resolved config that rebuilds the identical network), but no
optimiser state, log or checkpoint history, so it is a fraction of a run folder's size and can
be shipped or committed. It is written with ``flax.serialization.msgpack_serialize``: arrays are
raw bytes with their dtype and shape, everything else plain msgpack types. Reading it executes
nothing (no pickle)::

    {"format": "ssconv_jax.params", "format_version": 1,
     "config": the run folder's config.json as a JSON string,
     "source": {"run": folder it came from, "checkpoint": "best" | "latest", "step": int},
     "variables": {"params": {...}, "batch_stats": {...}}}
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import serialization

from ssconv_jax.common.config import ConfigError
from ssconv_jax.training.run_files import parse_run_config

__all__ = ["EXPORT_FORMAT", "EXPORT_VERSION", "is_exported", "load_exported", "save_exported"]

EXPORT_FORMAT = "ssconv_jax.params"
EXPORT_VERSION = 1


def save_exported(path: str | os.PathLike, variables: dict, config: dict,
                  source: dict | None = None) -> Path:
    """Write ``variables`` ({"params", "batch_stats"}, arrays as leaves) and ``config`` (the
    parsed content of the run's ``config.json``) to ``path`` atomically; returns the path."""
    missing = {"params", "batch_stats"} - set(variables)
    if missing:
        raise ValueError(f"variables: missing {sorted(missing)}")
    leaves = {k: jax.tree.map(np.asarray, variables[k]) for k in ("params", "batch_stats")}
    doc = {"format": EXPORT_FORMAT, "format_version": EXPORT_VERSION,
           "config": json.dumps(config), "source": dict(source or {}), "variables": leaves}
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(serialization.msgpack_serialize(doc))
    os.replace(tmp, path)
    return path


def is_exported(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a file (an exported run is one file; a run folder is a folder)."""
    return Path(path).is_file()


def load_exported(path: str | os.PathLike) -> tuple[dict[str, Any], dict, dict]:
    """(meta of the run's config.json (old key names migrated), variables {"params",
    "batch_stats"} of numpy arrays, source) of a file of :func:`save_exported`. A file that is
    not one (another format, a damaged or truncated file) is a ConfigError naming it."""
    path = Path(path)
    try:
        doc = serialization.msgpack_restore(path.read_bytes())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found") from None
    except Exception as exc:  # msgpack raises several types on bytes that are not msgpack
        raise ConfigError(f"{path}: not an exported ssconv_jax run ({type(exc).__name__})") from None
    if not isinstance(doc, dict) or doc.get("format") != EXPORT_FORMAT:
        raise ConfigError(f"{path}: not an exported ssconv_jax run (no format {EXPORT_FORMAT!r}; "
                          "`ssconv-jax export RUN OUT` writes one)")
    if doc.get("format_version") != EXPORT_VERSION:
        raise ConfigError(f"{path}: format_version {doc.get('format_version')!r}; this version "
                          f"reads {EXPORT_VERSION}")
    variables = doc.get("variables")
    if not isinstance(variables, dict) or not {"params", "batch_stats"} <= set(variables):
        raise ConfigError(f"{path}: no 'variables' with params and batch_stats")
    try:
        config = json.loads(doc["config"])
    except (KeyError, TypeError, json.JSONDecodeError):
        raise ConfigError(f"{path}: 'config' is not the JSON of a run's config.json") from None
    _, meta = parse_run_config(config, path)
    return meta, {"params": variables["params"], "batch_stats": variables["batch_stats"]}, \
        dict(doc.get("source") or {})
