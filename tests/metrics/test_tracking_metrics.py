"""Tracking metrics (6-PACK protocol) on hand-computed sequences."""

import json

import numpy as np
import pytest
from srt_helpers import BOTTLE, LAPTOP, rot, srt

from ssconv_jax.metrics.tracking import tracking_metrics


def test_tracking_metrics_known_errors():
    cube = np.full(3, 0.5)
    gt = srt(0.2, rot("x", 15), (0.0, 0.05, 0.7))
    shift = np.array([1.0, 0.0, 0.0])
    frames = [gt.copy(), gt.copy(), gt @ srt(R=rot("z", 10)), gt.copy()]
    frames[1][:3, 3] += 0.03 * shift  # IoU 7/13, t 3 cm
    frames[3][:3, 3] += 0.08 * shift  # IoU 2/18 < 0.25, t 8 cm
    laptop = {"class_id": LAPTOP, "gt_RTs": np.stack([gt] * 4), "gt_scales": np.stack([cube] * 4),
              "pred_RTs": np.stack(frames), "pred_scales": cube}
    bscales = np.array([0.3, 0.9, 0.3]) / np.linalg.norm([0.3, 0.9, 0.3])
    bgt = srt(0.3, np.eye(3), (0.1, 0.0, 0.8))
    bottle = {"class_id": BOTTLE, "gt_RTs": np.stack([bgt, bgt]), "gt_scales": bscales,
              "pred_RTs": np.stack([bgt @ srt(R=rot("y", 54)), bgt @ srt(R=rot("x", 20))]),
              "pred_scales": np.stack([bscales, bscales]), "handle_visible": [True, True]}
    ev = tracking_metrics([laptop, bottle])
    iou = ev.per_frame[0]["iou"]
    np.testing.assert_allclose(iou[[0, 1, 3]], [1.0, 7 / 13, 2 / 18], atol=1e-10)
    lap, bot = ev.per_class["laptop"], ev.per_class["bottle"]
    assert lap["n_frames"] == 4 and lap["n_sequences"] == 1
    assert lap["5deg5cm"] == pytest.approx(50.0) and lap["IoU25"] == pytest.approx(75.0)
    assert lap["r_err"] == pytest.approx(10 / 3) and lap["t_err"] == pytest.approx(1.0)
    assert bot["5deg5cm"] == pytest.approx(50.0) and bot["IoU25"] == pytest.approx(100.0)
    assert bot["r_err"] == pytest.approx(10.0, abs=1e-6) and bot["t_err"] == pytest.approx(0.0)
    assert ev.mean["5deg5cm"] == pytest.approx(50.0) and ev.mean["IoU25"] == pytest.approx(87.5)
    assert ev.mean["r_err"] == pytest.approx((10 / 3 + 10) / 2, abs=1e-6)
    assert ev.mean["t_err"] == pytest.approx(0.5) and ev.mean["n_frames"] == 6
    assert "| laptop | 1 | 4 | 50.0 | 75.0 | 3.3 | 1.0 |" in ev.table()
    assert json.loads(ev.to_json())["mean"]["IoU25"] == pytest.approx(87.5)
    # no frame above IoU 0.25: mean errors undefined
    lost = dict(laptop, pred_RTs=np.stack([frames[3]] * 4))
    assert np.isnan(tracking_metrics([lost]).mean["r_err"])
    with pytest.raises(ValueError, match="pred_RTs"):
        tracking_metrics([dict(laptop, pred_RTs=np.stack(frames[:3]))])
