"""Shared pieces of the scene writers: interpolation weights, random primitives, PNG writing."""

import numpy as np
import pytest
from PIL import Image

from ssconv_jax.data.synth.scene_parts import lerp_weights, random_primitive, save_png


def test_lerp_weights_interpolate_linearly():
    w = lerp_weights(7, 4)
    assert w.shape == (7, 4) and w.dtype == np.float32
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-6)
    samples = np.array([0.0, 1.0, 4.0, 9.0], np.float32)
    out = w @ samples
    assert out[0] == samples[0] and out[-1] == pytest.approx(samples[-1])
    x = np.linspace(0, 3, 7)  # output pixel i sits at x[i] in sample units
    np.testing.assert_allclose(out, np.interp(x, np.arange(4), samples), atol=1e-6)


def test_random_primitive_is_a_function_of_the_rng():
    a = random_primitive(np.random.default_rng(11))
    b = random_primitive(np.random.default_rng(11))
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.face_colors, b.face_colors)
    extents = np.ptp(a.vertices, axis=0)
    assert np.all(extents > 0.02) and np.all(extents < 0.13)  # the documented size ranges
    assert a.face_colors.min() >= 0 and a.face_colors.max() <= 1


def test_save_png_round_trip(tmp_path):
    depth = (np.arange(12 * 9, dtype=np.uint16) * 500).reshape(9, 12)
    rgb = np.random.default_rng(0).integers(0, 256, (9, 12, 3), dtype=np.uint8)
    save_png(str(tmp_path / "d.png"), depth)
    save_png(str(tmp_path / "c.png"), rgb)
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "d.png")), depth)
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "c.png")), rgb)
