"""Pieces that both scene writers (:mod:`~ssconv_jax.data.synth.bop_scenes` and
:mod:`~ssconv_jax.data.synth.nocs_scenes`) use: random distractor primitives, the interpolation
weights of the smooth background textures, PNG writing, and the checks that let a writer add to
a dataset root written earlier without destroying what it did not write."""

from __future__ import annotations

import os

import numpy as np
import trimesh
from PIL import Image

from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.sample import read_json
from ssconv_jax.data.synth import render as rd
from ssconv_jax.data.synth.meshes import same_entry

__all__ = ["check_files_unchanged", "check_same_camera", "earlier_runs", "lerp_weights",
           "random_primitive", "save_png"]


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


# ------------------------------------------------------------------------------------------------
# writing into a root that already holds a dataset


def check_same_camera(path: str, camera_json: dict) -> None:
    """Refuse (:class:`DatasetFormatError` naming ``path``) to replace the ``camera.json`` of a
    dataset root that already holds frames of another camera: the frames written earlier would
    then be described by the wrong intrinsics and image size."""
    if not os.path.exists(path):
        return
    old = read_json(path)
    if not same_entry(old, camera_json):
        keys = sorted(set(old) | set(camera_json)) if isinstance(old, dict) else []
        diff = ", ".join(f"{k} {old.get(k)!r} -> {camera_json.get(k)!r}" for k in keys
                         if not same_entry(old.get(k), camera_json.get(k)))
        raise DatasetFormatError(path, f"the dataset root holds frames of another camera "
                                       f"({diff or 'not a camera.json'}); use the same --width, "
                                       "--height and --depth-scale, or another dataset root")


def check_files_unchanged(files: dict[str, str]) -> None:
    """Refuse (:class:`DatasetFormatError` naming the file) to overwrite a text file (a model)
    that exists with other contents: the scenes written earlier into this root (another seed
    or configuration) use it, and their ground truth would change silently."""
    for path, text in files.items():
        if os.path.exists(path):
            with open(path) as fh:
                if fh.read() != text:
                    raise DatasetFormatError(path, "the dataset root holds another model of this "
                                                   "name (written with another --seed or config); "
                                                   "the scenes written earlier use it: use the "
                                                   "same --seed, or another dataset root")


def earlier_runs(info_path: str) -> list:
    """The records of the earlier runs into this root (their ``synth_info.json``, flattened),
    so that a second run into the same root does not lose them."""
    if not os.path.exists(info_path):
        return []
    old = read_json(info_path)
    if not isinstance(old, dict):
        return []
    return list(old.pop("earlier_runs", []) or []) + [old]
