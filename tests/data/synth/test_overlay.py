"""Overlays of pose estimates: the drawn silhouette of the posed model is the object's mask.

The reference masks come from tests/foreign_bop.py (an analytic ray / oriented-box intersection
per pixel centre, written by a tool chain that imports nothing of ssconv_jax), so drawing the
model with the ground-truth pose must cover what its full mask covers, and a wrong pose must not."""

import numpy as np
import pytest
from PIL import Image

from ssconv_jax.data.synth.overlay import (
    AXIS_COLOURS,
    GT_COLOUR,
    mask_iou,
    outline,
    overlay_pose,
    read_mesh_m,
    silhouette,
)
from tests.foreign_bop import axis_angle, write_cube_bop_dataset


@pytest.fixture(scope="module")
def foreign(tmp_path_factory):
    root = tmp_path_factory.mktemp("overlay_bop")
    return write_cube_bop_dataset(root, n_images=2)


def _full_mask(foreign, im_id, gt_id):
    path = f"{foreign.root}/{foreign.split}/{foreign.scene_id:06d}/mask/{im_id:06d}_{gt_id:06d}.png"
    return np.asarray(Image.open(path)) > 127


def test_the_ground_truth_pose_draws_the_ground_truth_mask(foreign):
    W, H = foreign.size
    for g in foreign.gt:
        mesh = read_mesh_m(f"{foreign.root}/models/obj_{g['obj_id']:06d}.ply")
        gt = _full_mask(foreign, g["im_id"], g["gt_id"])
        drawn, shade = silhouette(*mesh, g["R"], g["t_m"], foreign.K, W, H)
        assert mask_iou(drawn, gt) > 0.97, g
        assert np.all((shade[drawn] > 0) & (shade[drawn] <= 1)) and np.all(shade[~drawn] == 0)
        # a wrong pose draws elsewhere: 3 cm to the side, or turned by 90 degrees about the
        # camera's viewing direction (the box is 9 x 6 cm; the cube turned so changes little,
        # so it is shifted only)
        shifted, _ = silhouette(*mesh, g["R"], g["t_m"] + [0.03, 0.0, 0.0], foreign.K, W, H)
        assert mask_iou(shifted, gt) < 0.5
        if g["obj_id"] == 2:
            turned, _ = silhouette(*mesh, axis_angle(g["R"] @ [0, 0, 1], 90) @ g["R"], g["t_m"],
                                   foreign.K, W, H)
            assert mask_iou(turned, gt) < 0.8


def test_overlay_draws_estimate_axes_and_ground_truth_outline(foreign):
    W, H = foreign.size
    g = foreign.gt[0]
    mesh = read_mesh_m(f"{foreign.root}/models/obj_{g['obj_id']:06d}.ply")
    image = np.full((H, W, 3), 90, np.uint8)
    R_wrong, t_wrong = g["R"], g["t_m"] + [0.02, 0.01, 0.0]
    out, drawn = overlay_pose(image, mesh, R_wrong, t_wrong, foreign.K, g["R"], g["t_m"])
    assert out.shape == image.shape and out.dtype == np.uint8
    assert np.all(np.any(out[drawn] != 90, axis=-1))  # the estimate is painted
    gt_line = outline(_full_mask(foreign, g["im_id"], g["gt_id"]))
    # the ground truth's outline is in its colour (where no axis line crosses it)
    on_line = np.all(out[gt_line] == GT_COLOUR, axis=-1)
    assert on_line.mean() > 0.8
    for colour in AXIS_COLOURS:  # each axis is drawn
        assert np.any(np.all(out == colour, axis=-1)), colour
    # without a ground truth there is no outline
    plain, _ = overlay_pose(image, mesh, R_wrong, t_wrong, foreign.K)
    assert not np.any(np.all(plain == GT_COLOUR, axis=-1))


def test_outline_and_iou_on_hand_made_masks():
    m = np.zeros((6, 7), bool)
    m[1:5, 2:6] = True  # a 4 x 4 square
    line = outline(m)
    assert line.sum() == 12 and not line[2:4, 3:5].any()
    other = np.zeros_like(m)
    other[1:5, 4:6] = True
    assert mask_iou(m, other) == pytest.approx(8 / 16) and mask_iou(m, m) == 1.0
    assert mask_iou(np.zeros_like(m), np.zeros_like(m)) == 0.0
