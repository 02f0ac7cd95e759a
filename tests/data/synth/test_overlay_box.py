"""The category-level overlay: the posed box's corners and edges, projected by hand."""

from __future__ import annotations

import numpy as np

from ssconv_jax.data.synth.overlay import BOX_EDGES, box_corners, draw_box, overlay_box

K = np.array([[100.0, 0.0, 32.0], [0.0, 100.0, 24.0], [0.0, 0.0, 1.0]])


def test_box_corners_order_and_the_twelve_edges():
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
    c = box_corners(Rz, [0.1, 0.0, 1.0], [0.2, 0.4, 0.6])
    # corner 0 is (-w/2, -h/2, -d/2) in the object frame; Rz maps (x, y, z) to (-y, x, z)
    assert np.allclose(c[0], [0.1 + 0.2, -0.1, 0.7])
    assert np.allclose(c[7], [0.1 - 0.2, 0.1, 1.3])
    assert len(BOX_EDGES) == 12 and len(set(BOX_EDGES)) == 12
    lengths = sorted(round(float(np.linalg.norm(c[i] - c[j])), 6) for i, j in BOX_EDGES)
    assert lengths == [0.2] * 4 + [0.4] * 4 + [0.6] * 4  # 4 edges along each extent


def test_box_drawn_at_the_hand_projected_corners():
    image = np.zeros((48, 64, 3), np.uint8)
    # identity pose, box 0.2 x 0.1 x 0.2 m at 1 m: the front face (z = 0.9 m) projects to
    # u = 32 +- 100 * 0.1 / 0.9, v = 24 +- 100 * 0.05 / 0.9
    out = draw_box(image, np.eye(3), [0.0, 0.0, 1.0], [0.2, 0.1, 0.2], K, colour=(0, 255, 0),
                   width=1)
    u0, v0 = 32 - 10 / 0.9, 24 - 5 / 0.9  # corner 0: (-0.1, -0.05, 0.9)
    assert out[int(round(v0)), int(round(u0)), 1] == 255
    # the back face's corner (z = 1.1 m) too, and the box's centre pixel is left alone
    u1, v1 = 32 + 10 / 1.1, 24 + 5 / 1.1  # corner 7: (0.1, 0.05, 1.1)
    assert out[int(round(v1)), int(round(u1)), 1] == 255
    assert out[24, 32].tolist() == [0, 0, 0]
    # nothing else changed colour: only green line pixels
    drawn = np.any(out != 0, axis=-1)
    assert drawn.sum() > 0 and np.all(out[drawn] == [0, 255, 0])


def test_a_box_behind_the_camera_draws_nothing_and_overlay_adds_axes():
    image = np.full((48, 64, 3), 50, np.uint8)
    assert np.array_equal(draw_box(image, np.eye(3), [0, 0, -1.0], [0.2, 0.2, 0.2], K), image)
    out = overlay_box(image, np.eye(3), [0.0, 0.0, 1.0], [0.2, 0.1, 0.2], K, label="mug")
    # the x axis (red) runs from the centre (32, 24) to u = 32 + 100 * 0.1 = 42
    assert out[24, 37].tolist() == [255, 0, 0]
