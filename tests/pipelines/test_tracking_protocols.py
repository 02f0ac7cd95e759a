"""The tracking evaluation reports our and 6-PACK's metric protocols side by side
(:func:`~ssconv_jax.pipelines.tracking_run.score_tracks`, ``evaluate --protocol``); the rules
themselves are tested in tests/metrics/test_tracking_6pack.py."""

import numpy as np
import pytest

from ssconv_jax.cli import ParseError, build_parser
from ssconv_jax.cli.tasks import EVALUATE_OPTIONS
from ssconv_jax.pipelines.tracking_run import evaluate_tracking, score_tracks, tracking_table

CUBE = np.full(3, 0.1)


def _pose(dx):
    out = np.eye(4)
    out[:3, 3] = (dx, 0.0, 0.5)
    return out


def _track():
    # laptop (class 5): tracked frames 5 cm and 8 cm off, first-frame estimate 1 cm off
    return {"class_id": 5, "pred_RTs": np.stack([_pose(0.05), _pose(0.08)]), "pred_scales": CUBE,
            "gt_RTs": np.stack([_pose(0.0)] * 2), "gt_scales": CUBE,
            "init": {"pred_RT": _pose(0.01), "gt_RT": _pose(0.0), "gt_scales": CUBE}}


def test_both_protocols_side_by_side():
    evals = score_tracks([_track()])
    assert list(evals) == ["exact", "6pack"]
    # exact: 5 cm passes (<=), 8 cm fails: 50 %; 6pack: only the 1 cm first frame passes: 1 of 3
    assert evals["exact"].mean["5deg5cm"] == pytest.approx(50.0)
    assert evals["6pack"].mean["5deg5cm"] == pytest.approx(100 / 3)
    table = tracking_table(evals)
    assert "| laptop | 1 | 2 | 50.0 | 33.3 |" in table and "benchmark.py" in table
    one = score_tracks([_track()], "6pack")
    assert list(one) == ["6pack"] and tracking_table(one).startswith("protocol 6pack:\n| class |")
    with pytest.raises(ValueError, match="protocol"):
        score_tracks([_track()], "6-pack")
    with pytest.raises(ValueError, match="protocol"):  # refused before the run is even read
        evaluate_tracking("no/such/run", protocol="6-pack")


def test_evaluate_protocol_flag():
    assert EVALUATE_OPTIONS["--protocol"] == "protocol"
    args = build_parser().parse_args(["evaluate", "--checkpoint", "r", "--protocol", "6pack"])
    assert args.protocol == "6pack"
    assert build_parser().parse_args(["evaluate", "--checkpoint", "r"]).protocol is None
    with pytest.raises(ParseError, match="6-pack"):
        build_parser().parse_args(["evaluate", "--checkpoint", "r", "--protocol", "6-pack"])
