"""Small random sparse inputs shared by the tests (kept tiny: compile time dominates)."""

import os

import numpy as np

import ssconv_jax as sj

# One capacity and grid for most tests, so that compiled functions are shared between them.
CAPACITY = 64
GRID = (6, 6, 6)
FULL = 216  # a dilating output capacity that cannot overflow on GRID


def random_dense(shape=(8, 7, 6), channels=3, density=0.15, seed=0):
    """Dense grid (X, Y, Z, C) with a random fraction of active sites (all channels nonzero)."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=shape + (channels,)).astype(np.float32)
    active = rng.random(shape + (1,)) < density
    return np.where(active, x + np.sign(x) * 0.1, 0).astype(np.float32)


def random_sparse(irreps, shape=(6, 6, 6), density=0.2, capacity=CAPACITY, seed=0):
    irreps = sj.steerable_irreps(irreps) if isinstance(irreps, tuple) else irreps
    from e3nn_jax import Irreps

    dim = Irreps(irreps).dim
    x = random_dense(shape, dim, density, seed)
    return sj.SparseTensor.from_dense(x, capacity, irreps), x


def dense_conv(x, kernel):
    import jax

    return jax.lax.conv_general_dilated(
        x[None], kernel, (1, 1, 1), "SAME", dimension_numbers=("NDHWC", "DHWIO", "NDHWC")
    )[0]


def file_tree(root) -> dict:
    """{relative path: bytes} of every file under ``root`` (byte-level comparisons: a dataset
    written twice, or proof that nothing was overwritten)."""
    out = {}
    for d, _, files in os.walk(root):
        for f in files:
            p = os.path.join(d, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, root)] = fh.read()
    return out


def small_nocs_root(tmp_path_factory):
    """A tiny synthetic NOCS dataset (2 training and 1 test video of 3 frames, 320 x 240, seed
    0) in a fresh folder: the end-to-end category / tracking tests' data."""
    from ssconv_jax.data.synth.nocs_scenes import generate_nocs_dataset

    root = tmp_path_factory.mktemp("nocs")
    generate_nocs_dataset(root, 2, 1, 3, seed=0, image_size=(320, 240), progress=False)
    return root
