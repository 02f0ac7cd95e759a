"""ssconv_jax: Sparse Steerable Convolutions (SS-Conv) in JAX.

The functional core (sparse tensors, rulebooks, steerable bases, sparse convolution, norm,
gate, pooling, equivariance checks) is importable from here; Flax modules live in
``ssconv_jax.nn``.
"""

from ssconv_jax._checks import CapacityOverflowError
from ssconv_jax.activation import gate, gate_irreps
from ssconv_jax.basis import kernel_offsets, num_basis, steerable_basis, steerable_kernel
from ssconv_jax.conv import DATAFLOWS, apply_rulebook, sparse_conv
from ssconv_jax.equivariance import (
    assert_equivariant,
    basis_equivariance_error,
    equivariance_error,
    grid_rotations,
    rotate_sparse,
)
from ssconv_jax.irreps import steerable_irreps
from ssconv_jax.neighbors import Rulebook, build_rulebook, conv_rulebook, pool_rulebook
from ssconv_jax.norm import field_statistics, normalize_fields
from ssconv_jax.pool import avg_pool
from ssconv_jax.sparse import SparseTensor

__version__ = "0.1.0"

__all__ = [
    "DATAFLOWS",
    "CapacityOverflowError",
    "Rulebook",
    "SparseTensor",
    "apply_rulebook",
    "assert_equivariant",
    "avg_pool",
    "basis_equivariance_error",
    "build_rulebook",
    "conv_rulebook",
    "equivariance_error",
    "field_statistics",
    "gate",
    "gate_irreps",
    "grid_rotations",
    "kernel_offsets",
    "normalize_fields",
    "num_basis",
    "pool_rulebook",
    "rotate_sparse",
    "sparse_conv",
    "steerable_basis",
    "steerable_irreps",
    "steerable_kernel",
]
