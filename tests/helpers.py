"""Small random sparse inputs shared by the tests (kept tiny: compile time dominates)."""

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
