"""The maths of SS-Conv as pure functions (no Flax, no file IO).

=================  ==========================================================================
``sparse``         SparseTensor: a pytree with static capacity (padding rows inert)
``fold``           a stacked batch folded into one SparseTensor of its active rows, and back
``keys``           voxel coordinates as sortable int32 keys (shared by rulebooks and voxelisation)
``rulebook``       submanifold, dilating and pooling rulebooks (pair lists per kernel offset)
``basis``          steerable kernel basis: spherical harmonics x Gaussian shells x Clebsch-Gordan
``conv``           sparse convolution by gather -> matmul -> scatter (dataflows)
``pair_conv``      the default dataflow: chunked per-offset GEMMs up to the measured pair counts
``norm``           equivariant field statistics and normalisation
``gate``           gated nonlinearity
``pool``           average pooling over a pooling rulebook
``point_voxel``    voxelisation of clouds and Tensor-to-Point interpolation
``rotations``      Gram-Schmidt, 6D rotations, pose composition, Wigner-D feature rotation
``registration``   rigid fit (Kabsch) and trimmed ICP of a cloud onto an object model
``irreps``         the steerable irreps of a layer
``checks``         argument checks and the capacity-overflow error
``equivariance``   the 24 grid rotations and equivariance checks (public, for users' models)
=================  ==========================================================================

The curated names are exported from :mod:`ssconv_jax` itself (``sj.sparse_conv`` ...).
"""
