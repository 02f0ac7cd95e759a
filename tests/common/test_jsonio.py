"""The one JSON policy: strict JSON, non-finite floats as null, int keys back, atomic writes."""

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from ssconv_jax.common.jsonio import dumps, int_keys, jsonable, write_json


def test_non_finite_become_null_and_the_text_is_strict_json():
    doc = {"ap": np.array([0.5, np.nan]), "inf": float("inf"), "ninf": np.float32(-np.inf),
           "ok": np.float64(0.25)}
    text = dumps(doc)
    assert "NaN" not in text and "Infinity" not in text
    back = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard token {c}"))
    assert back == {"ap": [0.5, None], "inf": None, "ninf": None, "ok": 0.25}


def test_numpy_paths_and_tuples_become_plain_json():
    out = jsonable({"i": np.int64(3), "b": np.bool_(True), "t": (1, 2), "p": Path("/x/y"),
                    "m": np.eye(2, dtype=np.float32), 7: "seven"})
    assert out == {"i": 3, "b": True, "t": [1, 2], "p": "/x/y", "m": [[1.0, 0.0], [0.0, 1.0]],
                   "7": "seven"}
    assert type(out["i"]) is int and type(out["b"]) is bool
    with pytest.raises(TypeError, match="set"):
        jsonable({1, 2})


def test_int_keys_round_trip(tmp_path):
    per_object = {1: {"accuracy": 0.5}, 12: {"accuracy": math.nan}}
    path = write_json(tmp_path / "r.json", per_object)
    back = json.loads(path.read_text())
    assert set(back) == {"1", "12"}  # JSON keys are strings ...
    assert int_keys(back) == {1: {"accuracy": 0.5}, 12: {"accuracy": None}}  # ... read back as ints


def test_atomic_write_leaves_no_tmp_and_creates_parents(tmp_path):
    target = tmp_path / "a" / "b" / "out.json"
    write_json(target, {"x": 1})
    write_json(target, {"x": 2})  # replaces the file
    assert json.loads(target.read_text()) == {"x": 2}
    assert os.listdir(target.parent) == ["out.json"]


def test_failed_write_keeps_the_old_file(tmp_path):
    target = tmp_path / "out.json"
    write_json(target, {"x": 1})
    with pytest.raises(TypeError):
        write_json(target, {"x": object()})  # not serialisable: fails before anything is written
    assert json.loads(target.read_text()) == {"x": 1}
    assert os.listdir(tmp_path) == ["out.json"]
