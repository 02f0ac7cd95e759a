"""convert-nocs on a from-scratch copy of the published NOCS layout (tests/data/nocs_published.py):
the recovered poses match the fixture's truth; pickles only with the opt-in; the fit's rules."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ssconv_jax.data.convert.nocs import REPORT_FILE, convert_nocs, summary_line
from ssconv_jax.data.convert.similarity import SimilarityFitError, ransac_similarity
from ssconv_jax.data.readers.nocs import NocsDataset, decode_depth
from ssconv_jax.data.readers.nocs_pickles import frame_key, read_detections
from tests.data.nocs_published import write_published_nocs

SUBSETS = ("real/train", "camera/train", "real/test", "camera/val")


@pytest.fixture(scope="module")
def published(tmp_path_factory):
    root = tmp_path_factory.mktemp("nocs_published")
    truth, det = write_published_nocs(root)
    out = tmp_path_factory.mktemp("nocs_converted")
    report = convert_nocs(root, out, allow_pickle=True, progress=False)
    return root, out, truth, det, report


def _rot_deg(A, B):
    return float(np.degrees(np.arccos(np.clip((np.trace(A @ B.T) - 1) / 2, -1.0, 1.0))))


def test_recovered_poses_match_the_truth(published):
    """Fitted (train) and published (test) poses against the fixture's truth. Measured: rotation
    <= 0.14 deg, translation <= 0.30 mm, REAL scale exact (fixed to the size file's diagonal),
    CAMERA scale within 0.08 %; RMS residuals 0.4-0.6 mm (8-bit NOCS, mm depth)."""
    root, out, truth, _, report = published
    by_rel = {str(Path(k).relative_to(root)).lower(): v for k, v in truth.items()}
    n = 0
    for subset in SUBSETS:
        ds = NocsDataset(out, subset)
        for i, prefix in enumerate(ds.index):
            frame = ds[i]
            want = {t["inst_id"]: t for t in by_rel[str(Path(prefix).relative_to(out))]}
            assert sorted(frame.gt.inst_ids.tolist()) == sorted(want)
            for k, inst_id in enumerate(frame.gt.inst_ids):
                t = want[int(inst_id)]
                A, B = frame.gt.RTs[k], t["RT"]
                sa, sb = np.cbrt(np.linalg.det(A[:3, :3])), np.cbrt(np.linalg.det(B[:3, :3]))
                assert _rot_deg(A[:3, :3] / sa, B[:3, :3] / sb) < 0.5
                assert np.linalg.norm(A[:3, 3] - B[:3, 3]) < 1e-3
                assert abs(sa / sb - 1) < 2e-3
                np.testing.assert_allclose(frame.gt.scales[k], t["scales"], atol=1e-5)
                assert bool(frame.gt.handle_visible[k]) == t.get("handle_visible", True)
                n += 1
    assert n == 11  # 6 REAL train + 2 CAMERA train + 2 REAL test + 1 CAMERA val
    for subset, s in report["subsets"].items():
        assert s["inlier_ratio_min"] > 0.99 and s["rms_mm_max"] < 1.0, summary_line(subset, s)
    on_disk = json.loads((out / REPORT_FILE).read_text())
    assert set(on_disk["subsets"]) == set(SUBSETS)


def test_reader_takes_both_spellings_and_composed_depth(published):
    root, out, *_ = published
    cap = NocsDataset(root, "camera/train")  # CAMERA/ spelling
    assert cap.dir.endswith("CAMERA/train")
    frame = cap[0]
    assert frame.depth_m.max() == pytest.approx(1.1)  # the composed depth's table, not 32001
    low = NocsDataset(out, "camera/train")  # the converted root links the composed depth too
    assert low.dir.endswith("camera/train") and low[0].depth_m.max() == pytest.approx(1.1)
    enc = np.zeros((2, 2, 3), np.uint8)
    enc[0, 0, :2] = (32001 & 255, 32001 >> 8)
    enc[1, 1, :2] = (600 & 255, 600 >> 8)
    assert decode_depth(enc).tolist() == [[0, 0], [0, 600]]


def test_test_subsets_need_the_pickle_opt_in(published, tmp_path):
    root = published[0]
    with pytest.raises(ValueError, match="arbitrary code"):
        convert_nocs(root, tmp_path / "a", ["Real/test"], progress=False)
    rep = convert_nocs(root, tmp_path / "b", ["real/train"], progress=False)  # no pickle needed
    assert rep["subsets"]["real/train"]["instances"] == 6
    with pytest.raises(FileExistsError, match="overwrite"):
        convert_nocs(root, tmp_path / "b", ["real/train"], progress=False)
    with pytest.raises(ValueError, match="subsets: unknown subset"):
        convert_nocs(root, tmp_path / "c", ["real/val"], progress=False)


def test_detection_pickle_reads_with_opt_in(published):
    det_path = published[3]
    with pytest.raises(ValueError, match="arbitrary code"):
        read_detections(det_path)
    det = read_detections(det_path, allow_pickle=True)
    assert det["class_ids"].tolist() == [1, 6, 4] and det["masks"].shape == (480, 640, 3)
    assert frame_key(det_path) == ("scene_1", 0)


def test_ransac_rules_outliers_and_failure():
    rng = np.random.default_rng(3)
    src = rng.uniform(-0.5, 0.5, (400, 3))
    a = 0.7
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    dst = 0.25 * src @ R.T + np.array([0.1, -0.05, 0.7])
    dst[:120] += rng.uniform(-0.2, 0.2, (120, 3))  # 30 % gross outliers
    fit = ransac_similarity(src, dst, np.random.default_rng(0))
    assert fit.scale == pytest.approx(0.25, rel=1e-9)
    np.testing.assert_allclose(fit.sRT[:3, :3] / 0.25, R, atol=1e-9)
    assert fit.inliers[120:].all() and fit.inlier_ratio < 0.75 and fit.rms_inliers < 1e-12
    fixed = ransac_similarity(src, dst, np.random.default_rng(0), fixed_scale=0.3)
    assert fixed.scale == pytest.approx(0.3)
    with pytest.raises(SimilarityFitError, match="at least 5"):
        ransac_similarity(src[:4], dst[:4], rng)
    noise = rng.uniform(-1, 1, (400, 3))
    with pytest.raises(SimilarityFitError, match="inlier ratio"):
        ransac_similarity(src, noise, np.random.default_rng(0), min_ratio=0.9)
