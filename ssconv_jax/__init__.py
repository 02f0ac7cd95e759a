"""ssconv_jax: Sparse Steerable Convolutions (SS-Conv) in JAX.

The functional core (sparse tensors, rulebooks, steerable bases, sparse convolution, norm,
gate, pooling, equivariance checks) is importable from here; Flax modules live in
``ssconv_jax.nn``, data tools in ``ssconv_jax.data``, metrics in ``ssconv_jax.metrics`` (instance
level) and ``ssconv_jax.category_metrics`` (NOCS category level, tracking).

Names are loaded on first use (PEP 562), so ``import ssconv_jax.data...`` and the CLI do not pay
for importing jax and e3nn-jax until they need them.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "CapacityOverflowError": "_checks",
    "gate": "activation",
    "gate_irreps": "activation",
    "kernel_offsets": "basis",
    "num_basis": "basis",
    "steerable_basis": "basis",
    "steerable_kernel": "basis",
    "DATAFLOWS": "conv",
    "apply_rulebook": "conv",
    "sparse_conv": "conv",
    "assert_equivariant": "equivariance",
    "basis_equivariance_error": "equivariance",
    "equivariance_error": "equivariance",
    "grid_rotations": "equivariance",
    "rotate_sparse": "equivariance",
    "steerable_irreps": "irreps",
    "Rulebook": "neighbors",
    "build_rulebook": "neighbors",
    "conv_rulebook": "neighbors",
    "pool_rulebook": "neighbors",
    "tight_pair_capacity": "neighbors",
    "field_statistics": "norm",
    "normalize_fields": "norm",
    "avg_pool": "pool",
    "SparseTensor": "sparse",
    "compose_poses": "geometry",
    "geodesic_distance": "geometry",
    "gram_schmidt": "geometry",
    "rotate_features": "geometry",
    "rotation_from_6d": "geometry",
    "tensor_to_point": "interp",
    "trilinear_interpolate": "interp",
    "point_matching_loss": "losses",
    "point_features": "voxelize",
    # ``voxelize`` itself is not exported here: ``import ssconv_jax.voxelize`` (the submodule)
    # would replace the function attribute; use ``from ssconv_jax.voxelize import voxelize``.
    "evaluate_predictor": "evaluate",
    "NonFiniteLossError": "train",
    "TrainConfig": "train",
    "TrainState": "train",
    "TrainTask": "train",
    "Trainer": "train",
    "init_train_state": "train",
    "latest_step": "train",
    "load_run_config": "train",
    "plot_log": "train",
    "restore_checkpoint": "train",
    "save_checkpoint": "train",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'ssconv_jax' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"ssconv_jax.{module}"), name)
    globals()[name] = value  # cache: later lookups skip __getattr__
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
