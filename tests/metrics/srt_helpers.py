"""Hand-made sRTs for the category-level metric tests (tests/metrics/test_iou3d.py,
test_nocs_map.py, test_tracking_metrics.py)."""

import numpy as np

BOTTLE, BOWL, CAMERA, CAN, LAPTOP, MUG = 1, 2, 3, 4, 5, 6
CUBE = np.full(3, 0.1)  # a 10 cm cube with s = 1


def rot(axis, deg):
    """(3, 3) rotation by ``deg`` degrees about "x", "y" or "z"."""
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def srt(s=1.0, R=None, t=(0.0, 0.0, 0.0)):
    """(4, 4) sRT with scale ``s``, rotation ``R`` (identity) and translation ``t``."""
    out = np.eye(4)
    out[:3, :3] = s * (np.eye(3) if R is None else np.asarray(R))
    out[:3, 3] = t
    return out
