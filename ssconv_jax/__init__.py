"""ssconv_jax: Sparse Steerable Convolutions (SS-Conv) in JAX.

The functional core (sparse tensors, rulebooks, steerable bases, sparse convolution, norm,
gate, pooling, equivariance checks) is importable from here; Flax modules live in
``ssconv_jax.nn``, data tools in ``ssconv_jax.data``, metrics in ``ssconv_jax.metrics`` (instance level:
``pose``, ``instance_eval``; NOCS category level: ``iou3d``, ``nocs_map``; ``tracking``).

Names are loaded on first use (PEP 562), so ``import ssconv_jax.data...`` and the CLI do not pay
for importing jax and e3nn-jax until they need them.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "CapacityOverflowError": "core.checks",
    "gate": "core.gate",
    "gate_irreps": "core.gate",
    "kernel_offsets": "core.basis",
    "num_basis": "core.basis",
    "steerable_basis": "core.basis",
    "steerable_kernel": "core.basis",
    "DATAFLOWS": "core.conv",
    "apply_rulebook": "core.conv",
    "sparse_conv": "core.conv",
    "assert_equivariant": "core.equivariance",
    "basis_equivariance_error": "core.equivariance",
    "equivariance_error": "core.equivariance",
    "grid_rotations": "core.equivariance",
    "rotate_sparse": "core.equivariance",
    "steerable_irreps": "core.irreps",
    "Rulebook": "core.rulebook",
    "build_rulebook": "core.rulebook",
    "conv_rulebook": "core.rulebook",
    "pool_rulebook": "core.rulebook",
    "tight_pair_capacity": "core.rulebook",
    "field_statistics": "core.norm",
    "normalize_fields": "core.norm",
    "avg_pool": "core.pool",
    "SparseTensor": "core.sparse",
    "BatchFold": "core.fold",
    "fold_batch": "core.fold",
    "compose_poses": "core.rotations",
    "geodesic_distance": "core.rotations",
    "gram_schmidt": "core.rotations",
    "rotate_features": "core.rotations",
    "rotation_from_6d": "core.rotations",
    "icp_refine": "core.registration",
    "rigid_fit": "core.registration",
    "tensor_to_point": "core.point_voxel",
    "trilinear_interpolate": "core.point_voxel",
    "point_features": "core.point_voxel",
    "voxelize": "core.point_voxel",
    "point_matching_loss": "training.losses",
    "evaluate_predictor": "metrics.instance_eval",
    "NonFiniteLossError": "training.loop",
    "TrainingInterrupted": "training.loop",
    "Trainer": "training.loop",
    "TrainConfig": "training.config",
    "TrainState": "training.state",
    "TrainTask": "training.state",
    "init_train_state": "training.state",
    "train_step": "training.state",
    "latest_step": "training.checkpoints",
    "restore_checkpoint": "training.checkpoints",
    "save_checkpoint": "training.checkpoints",
    "load_run_config": "training.run_files",
    "plot_log": "training.run_files",
    "host_memory_policy": "common.host_memory",
    "restart_with_hugepages": "common.host_memory",
    "retain_host_memory": "common.host_memory",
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
