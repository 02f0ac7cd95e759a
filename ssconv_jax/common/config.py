"""Config dataclasses <-> plain dicts (JSON / YAML), one generic implementation for every config.

``config_from_dict(Cls, data)`` checks every key and value against the dataclass's annotations
before the constructor (and its own ``__post_init__`` range checks) runs:

* an unknown key is an error that names it and lists the known ones;
* a nested dict overrides the field's default value key by key (missing keys keep it);
* values are converted to the annotated type where that is lossless (``"1e-3"`` -> float, a
  YAML list -> tuple, a nested dict -> the nested config) and refused otherwise, with a message
  ``Cls.field: expected ..., got ...``; booleans are never taken for numbers;
* floats must be finite (NaN and infinities would be written into ``config.json`` and are never
  a meaningful setting).

``ConfigMixin`` gives a dataclass ``to_dict`` / ``from_dict`` / ``load`` (YAML or JSON, safe-loaded).

``rename_keys(data, renames)`` moves keys that an older version wrote under another name (a
table of dotted paths, e.g. ``model.backbone -> model.encoder.backbone``) before validation, so
that files written before a rename still load.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
import sys
import types
import typing
from collections.abc import Mapping
from typing import Any

import numpy as np
import yaml

__all__ = ["KEY_CONVERSIONS", "ConfigError", "ConfigMixin", "check_min_int", "config_from_dict",
           "config_to_dict", "load_mapping", "rename_keys"]


class ConfigError(ValueError):
    """A config key or value is invalid; the message starts with ``Class.field``."""


def check_min_int(where: str, value, minimum: int) -> None:
    """ConfigError ``"<where>: must be an integer >= <minimum>, got <value>"`` unless ``value`` is
    an integer (a Python or numpy int, not a bool) of at least ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ConfigError(f"{where}: must be an integer >= {minimum}, got {value!r}")


def _hints(cls) -> dict[str, Any]:
    module = sys.modules.get(cls.__module__)
    return typing.get_type_hints(cls, globalns=vars(module) if module else None)


def _union_args(tp) -> tuple | None:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return typing.get_args(tp)
    return None


def _describe(tp) -> str:
    args = _union_args(tp)
    if args:
        return " or ".join(_describe(a) for a in args)
    if tp is type(None):
        return "null"
    origin = typing.get_origin(tp)
    if origin is tuple:
        inner = typing.get_args(tp)
        if len(inner) == 2 and inner[1] is Ellipsis:
            return f"a list of {_describe(inner[0])}"
        return f"a list of {len(inner)} values" if inner else "a list"
    return {int: "an int", float: "a number", bool: "true or false", str: "a string"}.get(
        tp, getattr(tp, "__name__", str(tp)))


class _Mismatch(Exception):
    pass


def _convert(value, tp, where: str):
    """``value`` as type ``tp`` or _Mismatch (message built by the caller)."""
    if tp is Any:
        return value
    args = _union_args(tp)
    if args:
        if value is None:
            if type(None) in args:
                return None
            raise _Mismatch
        refused = None  # a precise refusal (e.g. a non-finite float) beats "expected ..."
        for a in args:  # the first alternative that takes the value (a None member is skipped)
            if a is type(None):
                continue
            try:
                return _convert(value, a, where)
            except _Mismatch:
                continue
            except ConfigError as e:
                refused = refused or e
        if refused is not None:
            raise refused
        raise _Mismatch
    if tp is type(None):
        if value is None:
            return None
        raise _Mismatch
    if tp is bool:
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        raise _Mismatch
    if tp is int:
        if isinstance(value, (bool, np.bool_)):
            raise _Mismatch
        if isinstance(value, (int, np.integer)):
            return int(value)
        if isinstance(value, (float, np.floating)) and float(value).is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(value.strip())
            except ValueError:
                raise _Mismatch from None
        raise _Mismatch
    if tp is float:
        if isinstance(value, (bool, np.bool_)):
            raise _Mismatch
        if isinstance(value, str):
            try:
                value = float(value.strip())
            except ValueError:
                raise _Mismatch from None
        if not isinstance(value, (int, float, np.integer, np.floating)):
            raise _Mismatch
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{where}: must be a finite number, got {value!r}")
        return value
    if tp is str:
        if isinstance(value, (str, os.PathLike)):
            return os.fspath(value)
        raise _Mismatch
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if isinstance(value, tp):
            return value
        if isinstance(value, Mapping):
            build = getattr(tp, "from_dict", None)
            if build is None or getattr(build, "__func__", None) is ConfigMixin.from_dict.__func__:
                return config_from_dict(tp, value, where)  # messages keep the full key path
            return build(value)
        raise _Mismatch
    origin = typing.get_origin(tp)
    if tp is tuple or origin is tuple:
        if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, (list, tuple, np.ndarray)):
            raise _Mismatch
        inner = typing.get_args(tp)
        if not inner:  # bare ``tuple``: nested lists become nested tuples
            return _deep_tuple(value)
        if len(inner) == 2 and inner[1] is Ellipsis:
            return tuple(_convert(v, inner[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(inner):
            raise _Mismatch
        pairs = zip(value, inner, strict=True)  # lengths checked above
        return tuple(_convert(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(pairs))
    if isinstance(tp, type):
        if isinstance(value, tp):
            return value
        raise _Mismatch
    return value


def _deep_tuple(value):
    if isinstance(value, (list, tuple)):
        return tuple(_deep_tuple(v) for v in value)
    return value


def config_from_dict(cls, data: Mapping[str, Any], where: str | None = None):
    """An instance of dataclass ``cls`` from ``data`` (missing keys take their defaults).

    Raises :class:`ConfigError` naming the key (``where.key``, ``where`` defaulting to the class
    name) for unknown keys, values of the wrong type and non-finite floats.
    """
    where = where or cls.__name__
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping of keys, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))}; known keys: "
                          f"{', '.join(sorted(fields))}")
    hints = _hints(cls)
    kwargs = {}
    for name, value in data.items():
        tp = hints.get(name, Any)
        key = f"{where}.{name}"
        base = _field_default(fields[name])
        if isinstance(value, Mapping) and dataclasses.is_dataclass(base) and not isinstance(base, type):
            # a partial nested dict overrides the field's own default (e.g. the tracking run's
            # model defaults), not the nested class's defaults
            value = _merged(config_to_dict(base), value)
        try:
            kwargs[name] = _convert(value, tp, key)
        except _Mismatch:
            raise ConfigError(f"{key}: expected {_describe(tp)}, got {value!r}") from None
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:
        msg = str(e)
        raise ConfigError(msg if msg.startswith(where) else f"{where}: {msg}") from None


def _field_default(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _merged(base: dict, update: Mapping) -> dict:
    out = dict(base)
    for k, v in update.items():
        out[k] = _merged(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else v
    return out


def config_to_dict(config) -> dict[str, Any]:
    """Plain dict of a config dataclass (nested configs as dicts, tuples as lists)."""
    def plain(v):
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, np.generic):
            return v.item()
        return v
    return plain(config)


_MISSING = object()

#: value conversions of :func:`rename_keys` entries, by name (names keep the tables plain data)
KEY_CONVERSIONS = {"flag_to_section": lambda flag: {} if flag else None}


def _lookup(data, parts):
    node = data
    for p in parts:
        if not isinstance(node, Mapping) or p not in node:
            return _MISSING
        node = node[p]
    return node


def rename_keys(data: Mapping[str, Any], renames, where: str = "config") -> tuple[dict, list[str]]:
    """``data`` (a nested dict) with old keys moved to their new names, and the moves made.

    ``renames``: ``(old dotted path, new dotted path)`` pairs, or triples whose third entry names
    a conversion of :data:`KEY_CONVERSIONS` (``"flag_to_section"``: a flag that became an
    optional section, ``two_stage: false`` -> ``steering: null``, true -> ``{}``, the section's
    defaults), applied in order. An entry applies when the old path is present and
    the new one is not; the value moves (converted), creating the new path's sections (an old
    flat value may become a key of a section of the same name: ``model.head: "mlp"`` ->
    ``model.head.kind``). A section on the new path that is null (an
    optional part switched off, e.g. ``model.steering: null``) takes no keys: the old value is
    dropped, and the move is listed as ``"old -> (dropped: new's section is null)"``. Both
    paths present with different values is a ConfigError naming ``where`` and both keys.

    Returns (a copy of ``data``'s dicts with the moves made (``data`` is not changed),
    ["old -> new", ...]).
    """
    out = _copy_dicts(data)
    done = []
    for entry in renames:
        old, new = entry[0], entry[1]
        convert = KEY_CONVERSIONS[entry[2]] if len(entry) > 2 else None
        o, n = old.split("."), new.split(".")
        value = _lookup(out, o)
        if value is _MISSING:
            continue
        present = _lookup(out, n)
        if present is not _MISSING:
            if n[:len(o)] != o and present != value:
                raise ConfigError(f"{where}: both {old!r} (an older name) and {new!r} are given")
            continue
        parent = _lookup(out, o[:-1]) if len(o) > 1 else out
        del parent[o[-1]]
        node, dropped = out, False
        for p in n[:-1]:
            if p in node and node[p] is None:
                dropped = True
                break
            if not isinstance(node.get(p, {}), dict):
                raise ConfigError(f"{where}: cannot move {old!r} to {new!r}: {p!r} is not a section")
            node = node.setdefault(p, {})
        if dropped:
            done.append(f"{old} -> (dropped: {new.rsplit('.', 1)[0]} is null)")
        else:
            node[n[-1]] = value if convert is None else convert(value)
            done.append(f"{old} -> {new}")
    return out, done


def _copy_dicts(data):
    if isinstance(data, Mapping):
        return {k: _copy_dicts(v) for k, v in data.items()}
    return data


def load_mapping(path) -> dict[str, Any]:
    """A YAML or JSON file's top-level mapping (safe-loaded: no object tags, no code)."""
    try:
        with open(path) as f:
            data = yaml.safe_load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML/JSON ({str(e).splitlines()[0]})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of config keys, got {type(data).__name__}")
    return data


class ConfigMixin:
    """``to_dict`` / ``from_dict`` / ``load`` for a config dataclass (see the module docstring)."""

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]):
        return config_from_dict(cls, data)

    @classmethod
    def load(cls, path):
        """From a YAML or JSON file."""
        return cls.from_dict(load_mapping(path))
