"""Published NOCS data end to end: convert-nocs on the from-scratch fixture, train on CAMERA
train + REAL train mixed, evaluate with the Mask R-CNN detections, re-score the saved
per-image predictions (command line throughout; tiny network, a few steps: plumbing only)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ssconv_jax.cli import main
from ssconv_jax.pipelines.category_run import CategoryRunConfig
from ssconv_jax.pipelines.category_task import CategoryBatches, CategorySample
from tests.data.nocs_published import write_published_nocs

TINY = "{name: tiny_l1, stages: [[[2, 2]], [[2, 2]]]}"


def _sample(subset, cid):
    z = np.zeros((4, 3), np.float32)
    return CategorySample(z, z, z, cid, np.eye(3, dtype=np.float32), z[0], z[0] + 0.1, False,
                          True, "p", 1, subset=subset)


def test_mixed_batches_follow_the_weights_and_the_step():
    samples = [_sample("camera/train", 1) for _ in range(30)] + [_sample("real/train", 2)
                                                                  for _ in range(6)]
    b = CategoryBatches(samples, (1, 2), 16, 4, seed=0, weights={"camera/train": 3.0,
                                                                 "real/train": 1.0})
    draws = np.concatenate([b(s)["obj_id"] for s in range(200)])
    frac_real = float(np.mean(draws == 2))
    assert abs(frac_real - 0.25) < 0.03  # 3 : 1, although REAL has 1/6 of the samples
    np.testing.assert_array_equal(b(7)["obj_id"], b(7)["obj_id"])  # a pure function of the step
    with pytest.raises(ValueError, match="no training sample of"):
        CategoryBatches(samples, (1, 2), 16, 4, weights={"camera/val": 1.0})
    old = CategoryRunConfig.from_dict({"train_split": "real/train"})  # a config of before
    assert old.train_subsets is None and old.subset_weights() == {"real/train": 1.0}


@pytest.mark.slow
def test_convert_train_mixed_evaluate_with_detections_and_score(tmp_path, capsys):
    root = tmp_path / "NOCS"
    _, det = write_published_nocs(root)
    det = Path(det)
    gt = tmp_path / "nocs_gt"
    assert main(["convert-nocs", str(root), "--out", str(gt), "--allow-pickle", "--quiet"]) == 0
    assert "real/train: 2/2 frames, 6 instances" in capsys.readouterr().out
    sets = [f"model.encoder.backbone={TINY}", "model.encoder.n_points=64", "model.head.kind=mlp",
            "model.head.hidden=[16]", "model.encoder.grid=16", "model.encoder.voxel_size=0.03",
            "model.steering=null", "train.steps=2", "train.batch_size=4", "train.log_every=1",
            "val_fraction=0.0", "train_subsets=[[camera/train, 3], [real/train, 1]]"]
    run = tmp_path / "run"
    argv = ["train", "--task", "category", "--dataset", str(gt), "--out", str(run), "--quiet"]
    assert main(argv + [x for s in sets for x in ("--set", s)]) == 0
    saved = json.loads((run / "config.json").read_text())["meta"]["run"]
    assert saved["train_subsets"] == [["camera/train", 3.0], ["real/train", 1.0]]
    assert main(["evaluate", "--checkpoint", str(run), "--split", "real/test",
                 "--detections", str(det.parent), "--quiet"]) == 2
    assert "arbitrary code" in capsys.readouterr().err
    assert main(["evaluate", "--checkpoint", str(run), "--split", "real/test", "--detections",
                 str(det.parent), "--allow-pickle", "--quiet", "--out", str(tmp_path / "ev")]) == 0
    assert "Mask R-CNN detections" in capsys.readouterr().out
    res = json.loads((tmp_path / "ev" / "results.json").read_text())
    # 3 detections: bottle and mug kept, the can's false positive is not a trained class
    assert res["detections"]["kept"] == 2 and res["detections"]["dropped_class"] == 1
    pred = np.load(tmp_path / "ev" / "predictions" / "results_test_scene_1_0000.npz")
    np.testing.assert_allclose(pred["pred_scores"], [0.98, 0.91], rtol=1e-6)
    assert pred["pred_RTs"].shape == (2, 4, 4) and pred["gt_RTs"].shape == (2, 4, 4)
    assert main(["score", str(tmp_path / "ev" / "predictions")]) == 0
    assert "| mAP (%) | exact IoU | legacy IoU |" in capsys.readouterr().out
