"""Tracking a user's sequence: the initial pose file, the frames folder without masks, and the
CLI's flag checks (no network: a run folder's config.json is enough to reach them)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from ssconv_jax.cli import main
from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.io.frames import read_frames_folder
from ssconv_jax.pipelines.tracking_predict import read_init_pose
from ssconv_jax.pipelines.tracking_task import compose_relative


def _pose(tmp_path, **doc):
    path = tmp_path / "pose.json"
    base = {"R": np.eye(3).tolist(), "t_m": [0.0, 0.1, 0.6], "size_m": [0.1, 0.2, 0.1]}
    base.update(doc)
    path.write_text(json.dumps({k: v for k, v in base.items() if v is not None}))
    return path


def test_init_pose_file(tmp_path):
    c, s = np.cos(0.3), np.sin(0.3)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    got = read_init_pose(_pose(tmp_path, R=np.round(R, 5).tolist(), class_id=6), (2, 6))
    assert np.allclose(got["R"], R, atol=1e-5) and np.allclose(got["R"].T @ got["R"], np.eye(3))
    assert got["class_id"] == 6 and got["instance"] == 0 and got["t"].tolist() == [0.0, 0.1, 0.6]
    # BOP keys in mm are read as pose JSONs are; one class: class_id may be left out
    doc = {"cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [0.0, 100.0, 600.0],
           "size_m": [0.1, 0.2, 0.1]}
    (tmp_path / "bop.json").write_text(json.dumps(doc))
    got = read_init_pose(tmp_path / "bop.json", (6,))
    assert got["class_id"] == 6 and np.allclose(got["t"], [0.0, 0.1, 0.6])


@pytest.mark.parametrize("doc, key", [
    ({"size_m": None}, "size_m"), ({"size_m": [0.1, -0.2, 0.1]}, "size_m"),
    ({"R": (2 * np.eye(3)).tolist()}, "R"), ({"R": np.diag([1.0, 1.0, -1.0]).tolist()}, "R"),
    ({"class_id": 3}, "class_id"), ({}, "class_id"), ({"class_id": 6, "instance": -1}, "instance"),
])
def test_init_pose_errors_name_the_key(tmp_path, doc, key):
    with pytest.raises(DatasetFormatError, match=key):
        read_init_pose(_pose(tmp_path, **doc), (2, 6))


def test_compose_relative_is_the_module_rule():
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    size = np.array([0.3, 0.4, 0.0])  # diagonal 0.5
    R2, t2, s2 = compose_relative(R, [1.0, 2.0, 3.0], size, np.eye(3), [0.2, 0.0, 0.0],
                                  [0.6, 0.8, 0.0])
    assert np.allclose(R2, R) and np.allclose(t2, [1.0, 2.1, 3.0]) and np.allclose(s2, [0.3, 0.4, 0.0])


def _sequence(folder, n=3, masks=()):
    folder.mkdir()
    (folder / "camera.json").write_text(json.dumps({"fx": 50.0, "fy": 50.0, "cx": 8.0, "cy": 6.0,
                                                    "depth_scale": 1.0}))
    for sub in ("depth", "mask"):
        (folder / sub).mkdir()
    for i in range(n):
        Image.fromarray(np.full((12, 16), 600, np.uint16)).save(folder / "depth" / f"{i:04d}.png")
    for name in masks:
        Image.fromarray(np.full((12, 16), 255, np.uint8)).save(folder / "mask" / name)
    return folder


def test_frames_folder_of_a_sequence(tmp_path):
    layout = read_frames_folder(_sequence(tmp_path / "f", masks=("0001_6.png", "0001_6_1.png")))
    assert [f.name for f in layout.frames] == ["0000", "0001", "0002"]
    assert layout.frames[0].masks == {} and sorted(layout.frames[1].masks) == [(6, 0), (6, 1)]
    assert layout.depth_scale == 1.0 and layout.frames[0].rgb is None
    with pytest.raises(DatasetFormatError, match="0001_6_0.png"):  # the same mask twice
        read_frames_folder(_sequence(tmp_path / "g", masks=("0001_6.png", "0001_6_0.png")))


@pytest.fixture
def fake_runs(tmp_path):
    runs = {}
    for task in ("tracking", "category"):
        runs[task] = tmp_path / task
        runs[task].mkdir()
        (runs[task] / "config.json").write_text(json.dumps({"meta": {"task": task}}))
    return runs


@pytest.mark.parametrize("task, extra, flag", [
    ("tracking", [], "--init"),
    ("tracking", ["--init", "p.json", "--batch-size", "4"], "--batch-size"),
    ("tracking", ["--init", "p.json", "--models", "m"], "--models"),
    ("tracking", ["--init", "p.json", "--task", "category"], "--task"),
    ("category", ["--init", "p.json"], "--init"),
])
def test_cli_flag_checks(fake_runs, tmp_path, capsys, task, extra, flag):
    argv = ["predict", "--checkpoint", str(fake_runs[task]), "--frames", str(tmp_path),
            "--out", str(tmp_path / "o"), *extra]
    assert main(argv) == 2
    assert flag in capsys.readouterr().err
