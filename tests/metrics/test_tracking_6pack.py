"""The 6-PACK ``benchmark.py`` tracking protocol (``protocol="6pack"``): one hand-made sequence
per rule whose result changes with that rule, values worked out by hand below; and the default
("exact") protocol left as it was."""

import json

import numpy as np
import pytest
from srt_helpers import CAMERA, LAPTOP, MUG, rot, srt

from ssconv_jax.metrics.tracking import protocols_table, sixpack_frame_errors, tracking_metrics

CUBE = np.full(3, 0.1)  # 10 cm cube, s = 1
GT = srt(1.0, np.eye(3), (0.0, 0.0, 0.5))  # identity rotation: exact traces, no round-off


def _seq(cid, preds, **extra):
    """A sequence tracking a fixed ground truth GT / CUBE with the poses ``preds``."""
    F = len(preds)
    return {"class_id": cid, "pred_RTs": np.stack(preds), "pred_scales": CUBE,
            "gt_RTs": np.stack([GT] * F), "gt_scales": CUBE, **extra}


def _shifted(dx):
    out = GT.copy()
    out[0, 3] += dx
    return out


def test_strict_thresholds():
    # a frame exactly 5 cm off (x only: 1000 * 0.05 = 50.0 and 100 * 0.05 = 5.0 in floats) and
    # a perfect one: "exact" counts t <= 5 cm (both pass), benchmark.py t_mm < 50 (one passes)
    seq = _seq(LAPTOP, [_shifted(0.05), GT.copy()])
    assert sixpack_frame_errors(_shifted(0.05), GT, CUBE, LAPTOP)[1:] == (0.0, 50.0)
    assert tracking_metrics([seq]).mean["5deg5cm"] == pytest.approx(100.0)
    six = tracking_metrics([seq], protocol="6pack")
    assert six.mean["5deg5cm"] == pytest.approx(50.0)
    assert six.per_frame[0]["t_err"][0] == 5.0  # reported in cm


def test_ground_truth_size_for_both_boxes():
    # pose perfect, predicted box a quarter of the side: exact IoU (1/4)^3 = 1/64 < 0.25, so no
    # IoU25 and no mean errors; benchmark.py scores the GT box for both: identical boxes, IoU 1
    seq = dict(_seq(CAMERA, [GT.copy()]), pred_scales=CUBE / 4)
    ex = tracking_metrics([seq])
    assert ex.per_frame[0]["iou"][0] == pytest.approx(1 / 64)
    assert ex.mean["IoU25"] == 0.0 and np.isnan(ex.mean["r_err"])
    six = tracking_metrics([seq], protocol="6pack")
    assert six.per_frame[0]["iou"][0] == pytest.approx(1.0)
    assert six.mean["IoU25"] == 100.0 and six.mean["r_err"] == 0.0 and six.mean["t_err"] == 0.0
    # the predicted scale factor is replaced too: a pose with s = 2 still has the GT's box
    big = GT.copy()
    big[:3, :3] *= 2.0
    assert sixpack_frame_errors(big, GT, CUBE, CAMERA)[0] == pytest.approx(1.0)


def test_mug_never_symmetric():
    # a mug with its handle hidden, turned 180 deg about its y axis. "exact": symmetric, so the
    # rotation error is 0 (y axes agree) and the IoU 1 (rotated GT box = predicted box).
    # benchmark.py: never symmetric, r_err = 180 deg, and the legacy IoU is 4/23: per corner the
    # interval [min(x, y, z), max(x, y, z)] is [+-h, 0.5 +- h] (h = 0.05); the 4 corners with
    # y > 0 overlap on 0.5 - 2h = 0.4, the 4 with y < 0 on 0.5, so I = 0.4^4 0.5^4 = 0.0016;
    # each box's product is 0.5 * 0.4 * (0.6 * 0.5)^3 = 0.0054; IoU = 0.0016 / (0.0108 - 0.0016)
    turned = GT @ srt(R=rot("y", 180))
    seq = _seq(MUG, [turned], handle_visible=False)
    ex = tracking_metrics([seq])
    assert ex.per_frame[0]["r_err"][0] == pytest.approx(0.0, abs=1e-6)
    assert ex.mean["5deg5cm"] == 100.0 and ex.mean["IoU25"] == 100.0
    six = tracking_metrics([seq], protocol="6pack")
    assert six.per_frame[0]["iou"][0] == pytest.approx(4 / 23)
    assert six.per_frame[0]["r_err"][0] == pytest.approx(180.0)
    assert six.mean["5deg5cm"] == 0.0 and six.mean["IoU25"] == 0.0
    assert np.isnan(six.mean["r_err"])  # no frame above IoU 0.25


def test_first_frame_scored():
    # tracked frame 8 cm off (fails 5deg5cm); the initial estimate 1 cm off (passes).
    # "exact" scores the tracked frame only (0 %), benchmark.py also the first frame (50 %)
    seq = _seq(LAPTOP, [_shifted(0.08)],
               init={"pred_RT": _shifted(0.01), "gt_RT": GT, "gt_scales": CUBE})
    ex = tracking_metrics([seq])
    assert ex.mean["5deg5cm"] == 0.0 and ex.mean["n_frames"] == 1
    six = tracking_metrics([seq], protocol="6pack")
    assert six.mean["5deg5cm"] == pytest.approx(50.0) and six.mean["n_frames"] == 2
    np.testing.assert_allclose(six.per_frame[0]["t_err"], [1.0, 8.0], atol=1e-9)


def test_unclipped_arccos_fails_the_frame():
    # a 3x3 diag(1+e, 1+e, (1+e)^-2), det 1: trace 3 + 3e^2 > 3, so benchmark.py's arccos of
    # (trace - 1) / 2 > 1 is NaN: the frame fails 5deg5cm and is left out of the r_err mean.
    # "exact" normalises the columns (identity, r_err 0): both frames pass
    e = 1e-6
    odd = GT.copy()
    odd[:3, :3] = np.diag([1 + e, 1 + e, (1 + e) ** -2])
    seq = _seq(LAPTOP, [odd, GT.copy()])
    assert tracking_metrics([seq]).mean["5deg5cm"] == 100.0
    six = tracking_metrics([seq], protocol="6pack")
    assert np.isnan(six.per_frame[0]["r_err"][0])
    assert six.mean["5deg5cm"] == pytest.approx(50.0) and six.mean["r_err"] == 0.0
    # a pose whose last row is not (0, 0, 0, 1): benchmark.py's failure value
    bad = GT.copy()
    bad[3, 0] = 1e-3
    assert sixpack_frame_errors(bad, GT, CUBE, LAPTOP)[1:] == (10000.0, 10000.0)


def test_exact_protocol_unchanged_and_side_by_side():
    seq = _seq(LAPTOP, [_shifted(0.05), _shifted(0.08)],
               init={"pred_RT": _shifted(0.01), "gt_RT": GT, "gt_scales": CUBE})
    plain = {k: v for k, v in seq.items() if k != "init"}
    ex = tracking_metrics([seq], protocol="exact")
    assert ex.to_dict() == tracking_metrics([plain]).to_dict()  # "init" ignored by "exact"
    assert ex.protocol == "exact" and ex.iou_method == "exact"
    six = tracking_metrics([seq], protocol="6pack")
    assert json.loads(six.to_json())["protocol"] == "6pack" and six.iou_method == "legacy"
    table = protocols_table({"exact": ex, "6pack": six})
    assert "| 5deg5cm exact | 5deg5cm 6pack |" in table
    # 5deg5cm: exact 1 of 2 (5 cm passes), 6pack 1 of 3 (the 1 cm first frame only)
    assert "| laptop | 1 | 2 | 50.0 | 33.3 |" in table
    with pytest.raises(ValueError, match="legacy"):
        tracking_metrics([seq], iou_method="exact", protocol="6pack")
    with pytest.raises(ValueError, match="protocol"):
        tracking_metrics([seq], protocol="benchmark")
