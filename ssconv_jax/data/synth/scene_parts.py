"""Pieces that both scene writers (:mod:`~ssconv_jax.data.synth.bop_scenes` and
:mod:`~ssconv_jax.data.synth.nocs_scenes`) use: random distractor primitives, the interpolation
weights of the smooth background textures, and PNG writing."""

from __future__ import annotations

import numpy as np
import trimesh
from PIL import Image

from ssconv_jax.data.synth import render as rd

__all__ = ["lerp_weights", "random_primitive", "save_png"]


def random_primitive(rng: np.random.Generator) -> rd.Geometry:
    """A random box (3-9 cm sides) or cylinder (radius 1.5-4 cm, height 4-12 cm), centred at
    the origin, in one random colour with a little per-face variation (distractors and
    occluders). Draws from ``rng`` in a fixed order (the generated data depend on it)."""
    if rng.random() < 0.5:
        mesh = trimesh.creation.box(extents=rng.uniform(0.03, 0.09, size=3))
    else:
        mesh = trimesh.creation.cylinder(radius=rng.uniform(0.015, 0.04),
                                         height=rng.uniform(0.04, 0.12), sections=20)
    base = rng.uniform(0.1, 0.95, size=3)
    colors = np.clip(base + rng.uniform(-0.05, 0.05, size=(len(mesh.faces), 3)), 0, 1)
    return rd.Geometry(mesh.vertices, mesh.faces, colors.astype(np.float32))


def lerp_weights(n_out: int, n_in: int) -> np.ndarray:
    """(n_out, n_in) float32 linear-interpolation weights from n_in samples (n_in >= 2) to n_out
    pixels spanning the same interval: ``weights @ samples`` upsamples along one axis."""
    x = np.linspace(0.0, n_in - 1.0, n_out)
    i0 = np.minimum(np.floor(x).astype(int), n_in - 2)
    w = np.zeros((n_out, n_in), dtype=np.float32)
    w[np.arange(n_out), i0] = 1.0 - (x - i0)
    w[np.arange(n_out), i0 + 1] = x - i0
    return w


def save_png(path: str, array: np.ndarray) -> None:
    """Write ``array`` ((H, W) or (H, W, 3), uint8 or uint16) as a PNG at zlib level 1: the
    writers produce many images, so encoding speed matters more than file size."""
    Image.fromarray(array).save(path, compress_level=1)
