"""``ssconv-jax score`` on hand-made NOCS result files where the exact and the legacy 3D IoU
differ, with the values worked out by hand here; tracked sequences under both protocols."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from ssconv_jax.cli import main

LAPTOP = 5  # not symmetric: no maximum over rotations about y


def _srt(t):
    out = np.eye(4)
    out[:3, 3] = t
    return out


def _image(shift_m):
    """One laptop: the ground truth a 10 cm cube 1 m in front of the camera, the prediction
    the same cube shifted by ``shift_m`` along x (sRT = identity rotation and scale, the size
    in ``scales``)."""
    return {"gt_class_ids": np.array([LAPTOP]), "gt_RTs": _srt([0, 0, 1.0])[None],
            "gt_scales": np.full((1, 3), 0.1), "gt_handle_visibility": np.array([1]),
            "pred_class_ids": np.array([LAPTOP]), "pred_scores": np.array([0.9]),
            "pred_RTs": _srt([shift_m, 0, 1.0])[None], "pred_scales": np.full((1, 3), 0.1)}


def test_hand_values_of_both_ious():
    from ssconv_jax.metrics.iou3d import iou_3d, iou_3d_nocs_legacy

    # exact: the cubes overlap 8 x 10 x 10 cm of 10 x 10 x 10 each: 800 / (2000 - 800)
    exact = 800 / 1200
    # legacy: per corner (sx, sy, sz) of the cube at (0, 0, 1) the "interval" [min(x, y), z];
    # the shifted cube's x is 2 cm larger, which changes min(x, y) only where sx < 0 < sy
    # (-5 -> -3 cm). Intervals (m): sz = +1: hi = 1.05, sz = -1: hi = 0.95; lo = +0.05 for
    # (+, +), else -0.05 (and -0.03 for the shifted cube's (-, +)).
    vol1 = (1.05 - 0.05) * 1.10 ** 3 * (0.95 - 0.05) * 1.00 ** 3
    vol2 = (1.05 - 0.05) * 1.10 * 1.08 * 1.10 * (0.95 - 0.05) * 1.00 * 0.98 * 1.00
    inter = vol2  # every shifted interval lies inside the first cube's
    legacy = inter / (vol1 + vol2 - inter)
    assert legacy == pytest.approx(1.08 * 0.98 / 1.10, abs=1e-12)  # 0.96218, not 0.667
    args = (_srt([0, 0, 1.0]), np.full(3, 0.1), _srt([0.02, 0, 1.0]), np.full(3, 0.1))
    assert iou_3d(*args) == pytest.approx(exact, abs=1e-9)
    assert iou_3d_nocs_legacy(*args) == pytest.approx(legacy, abs=1e-9)


def test_score_folder_exact_vs_legacy(tmp_path, capsys):
    d = tmp_path / "results"
    d.mkdir()
    np.savez(d / "results_test_scene_1_0000.npz", **_image(0.02))
    with open(d / "results_test_scene_1_0001.pkl", "wb") as fh:  # a published-style pickle
        pickle.dump(_image(0.02), fh)
    assert main(["score", str(d)]) == 2
    assert "--allow-pickle" in capsys.readouterr().err
    out = tmp_path / "s.json"
    assert main(["score", str(d), "--allow-pickle", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| IoU75 | 0.0 | 100.0 |" in text  # exact 0.667 < 0.75 <= legacy 0.962
    assert "| IoU50 | 100.0 | 100.0 |" in text
    assert "| 5deg2cm | 100.0 | 100.0 |" in text  # 2 cm error passes (<=) in both
    doc = json.loads(out.read_text())
    assert doc["n_files"] == 2
    assert doc["exact"]["mAP"]["IoU75"] == 0.0 and doc["legacy"]["mAP"]["IoU75"] == 1.0


def test_score_tracking_both_protocols(tmp_path, capsys):
    d = tmp_path / "tracks"
    d.mkdir()
    F = 3
    gt = np.stack([_srt([0.0, 0.0, 1.0])] * F)
    pred = gt.copy()
    pred[:, 0, 3] = 0.05  # 5 cm off: passes exact's <= 5 cm, fails 6-PACK's strict < 50 mm
    np.savez(d / "seq0.npz", class_id=np.array(LAPTOP), pred_RTs=pred, gt_RTs=gt,
             pred_scales=np.full(3, 0.1), gt_scales=np.full(3, 0.1))
    assert main(["score", str(d), "--out", str(tmp_path / "t.json")]) == 0
    doc = json.loads((tmp_path / "t.json").read_text())
    assert doc["exact"]["mean"]["5deg5cm"] == 100.0
    assert doc["6pack"]["mean"]["5deg5cm"] == 0.0
    assert "5deg5cm exact | 5deg5cm 6pack" in capsys.readouterr().out
    assert main(["score", str(d), "--protocol", "6pack"]) == 0


def test_score_errors_name_the_folder(tmp_path, capsys):
    assert main(["score", str(tmp_path / "missing")]) == 2
    assert "missing: folder not found" in capsys.readouterr().err
    (tmp_path / "x.npz").write_bytes(b"not a zip")
    assert main(["score", str(tmp_path)]) == 2
    assert "x.npz: cannot read npz" in capsys.readouterr().err


def test_score_names_an_inconsistent_file(tmp_path, capsys):
    bad = _image(0.0)
    bad["pred_scores"] = np.array([0.9, 0.8])  # two scores for one prediction
    np.savez(tmp_path / "results_test_scene_1_0003.npz", **bad)
    assert main(["score", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "results_test_scene_1_0003.npz: pred_scores has 2 entries for 1 preds" in err
