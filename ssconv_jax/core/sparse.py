"""SparseTensor: active voxel sites of one sample, with a fixed (static) capacity.

Layout (one sample; a batch is a leading axis added by ``jax.vmap``)::

    coords    (capacity, 3) int32    voxel indices (i, j, k) on the grid ``spatial_shape``
    features  (capacity, C)          rows in the order of ``irreps`` (C == irreps.dim)
    mask      (capacity,)   bool     True on active rows
    overflow  ()            bool     True if an op wanted more rows than ``capacity``

Padding rows (mask False) hold zero features and the sentinel coordinate ``spatial_shape`` (one
past the last index on every axis): scatters into the grid drop them, and every op in this
package keeps them inert (zero output, zero gradient).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import e3nn_jax as e3nn
import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.core.checks import as_irreps, check_capacity, concrete_value, raise_if_overflow
from ssconv_jax.core.keys import in_grid

__all__ = ["SparseTensor"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SparseTensor:
    """Fixed-capacity sparse voxel tensor (a pytree; ``irreps`` and ``spatial_shape`` are static)."""

    coords: jax.Array
    features: jax.Array
    mask: jax.Array
    overflow: jax.Array
    irreps: e3nn.Irreps = dataclasses.field(metadata=dict(static=True))
    spatial_shape: tuple[int, int, int] = dataclasses.field(metadata=dict(static=True))

    # ----------------------------------------------------------------- properties
    @property
    def capacity(self) -> int:
        return self.coords.shape[-2]

    @property
    def num_active(self) -> jax.Array:
        """Number of active rows, shape () (or (B,) for a stacked batch)."""
        return jnp.sum(self.mask, axis=-1)

    @property
    def sentinel(self) -> jax.Array:
        return jnp.asarray(self.spatial_shape, jnp.int32)

    @property
    def irreps_array(self) -> e3nn.IrrepsArray:
        """Features as an ``e3nn.IrrepsArray`` of shape (capacity, C)."""
        return e3nn.IrrepsArray(self.irreps, self.features)

    def replace(self, **changes) -> "SparseTensor":
        """A copy with some fields changed (e.g. new ``features`` and ``irreps``)."""
        new = dataclasses.replace(self, **changes)
        if new.features.shape[-1] != new.irreps.dim:
            raise ValueError(
                f"features has {new.features.shape[-1]} channels but irreps {new.irreps} "
                f"has dimension {new.irreps.dim}"
            )
        return new

    def with_features(self, features: jax.Array, irreps=None) -> "SparseTensor":
        """Same sites, new features (zeroed on padding rows so they stay inert)."""
        irreps = self.irreps if irreps is None else as_irreps(irreps, "irreps")
        features = jnp.where(self.mask[..., None], features, 0)
        return self.replace(features=features, irreps=irreps)

    # --------------------------------------------------------------- constructors
    @classmethod
    def from_dense(cls, x, capacity: int, irreps=None) -> "SparseTensor":
        """Sparse view of a dense grid ``x`` (X, Y, Z, C); active = any channel != 0.

        Active sites are listed in raster (C) order. ``irreps`` defaults to ``C x 0e``.
        If more than ``capacity`` sites are active the first ``capacity`` are kept and the
        overflow flag is set (raised as an error right away when called outside ``jit``).
        """
        x = jnp.asarray(x)
        if x.ndim != 4:
            raise ValueError(f"x must have shape (X, Y, Z, C), got {x.shape}")
        irreps = as_irreps(f"{x.shape[-1]}x0e" if irreps is None else irreps, "irreps")
        if irreps.dim != x.shape[-1]:
            raise ValueError(f"x has {x.shape[-1]} channels but irreps {irreps} has dim {irreps.dim}")
        capacity = check_capacity(capacity)
        _check_finite(x, "x")
        spatial_shape = tuple(int(s) for s in x.shape[:3])
        active = jnp.any(x != 0, axis=-1)
        (i, j, k) = jnp.nonzero(active, size=capacity, fill_value=0)
        n = jnp.sum(active)
        mask = jnp.arange(capacity) < n
        coords = jnp.stack([i, j, k], axis=-1).astype(jnp.int32)
        coords = jnp.where(mask[:, None], coords, jnp.asarray(spatial_shape, jnp.int32))
        features = jnp.where(mask[:, None], x[i, j, k], 0)
        st = cls(coords, features, mask, n > capacity, irreps, spatial_shape)
        raise_if_overflow(st.overflow, f"SparseTensor.from_dense: capacity={capacity}")
        return st

    @classmethod
    def from_coords(
        cls,
        coords,
        features,
        spatial_shape: Sequence[int],
        irreps=None,
        capacity: int | None = None,
        mask=None,
    ) -> "SparseTensor":
        """Build from unique voxel coordinates (N, 3) and their features (N, C).

        Rows with ``mask`` False are padding. Coordinates outside the grid raise a ValueError
        when the values are concrete (outside ``jit``) and are masked out under ``jit``. With
        ``capacity`` > N the tensor is padded; ``capacity`` < N raises. Duplicate coordinates
        are not merged here (voxelisation does that): they are rejected when concrete.
        """
        coords = jnp.asarray(coords)
        features = jnp.asarray(features)
        if coords.ndim != 2 or coords.shape[-1] != 3:
            raise ValueError(f"coords must have shape (N, 3), got {coords.shape}")
        if not jnp.issubdtype(coords.dtype, jnp.integer):
            raise TypeError(f"coords must be an integer array, got dtype {coords.dtype}")
        if features.ndim != 2 or features.shape[0] != coords.shape[0]:
            raise ValueError(
                f"features must have shape (N, C) with N = {coords.shape[0]}, got {features.shape}"
            )
        irreps = as_irreps(f"{features.shape[-1]}x0e" if irreps is None else irreps, "irreps")
        if irreps.dim != features.shape[-1]:
            raise ValueError(
                f"features has {features.shape[-1]} channels but irreps {irreps} has dim {irreps.dim}"
            )
        _check_finite(features, "features")
        spatial_shape = tuple(int(s) for s in spatial_shape)
        if len(spatial_shape) != 3 or min(spatial_shape) < 1:
            raise ValueError(f"spatial_shape must be 3 positive ints, got {spatial_shape}")
        n = coords.shape[0]
        mask = jnp.ones((n,), bool) if mask is None else jnp.asarray(mask, bool)
        coords = coords.astype(jnp.int32)
        shape = jnp.asarray(spatial_shape, jnp.int32)
        inside = in_grid(coords, spatial_shape)
        _check_concrete_coords(coords, mask, inside, spatial_shape)
        mask = mask & inside
        capacity = n if capacity is None else check_capacity(capacity)
        if capacity < n:
            raise ValueError(f"capacity={capacity} is smaller than the number of rows N={n}")
        pad = capacity - n
        coords = jnp.where(mask[:, None], coords, shape)
        features = jnp.where(mask[:, None], features, 0)
        coords = jnp.concatenate([coords, jnp.broadcast_to(shape, (pad, 3))])
        features = jnp.concatenate([features, jnp.zeros((pad, features.shape[1]), features.dtype)])
        mask = jnp.concatenate([mask, jnp.zeros((pad,), bool)])
        return cls(coords, features, mask, jnp.asarray(False), irreps, spatial_shape)

    # ---------------------------------------------------------------- conversions
    def to_dense(self) -> jax.Array:
        """Dense grid (X, Y, Z, C) with zeros at inactive sites (vmap adds the batch axis)."""
        return _to_dense(self)

    def _to_dense_one(self) -> jax.Array:
        if self.coords.ndim != 2:
            return jax.vmap(SparseTensor._to_dense_one)(self)
        c = jnp.where(self.mask[:, None], self.coords, self.sentinel)
        grid = jnp.zeros(self.spatial_shape + (self.features.shape[-1],), self.features.dtype)
        return grid.at[c[:, 0], c[:, 1], c[:, 2]].add(self.features, mode="drop")

    def check(self) -> "SparseTensor":
        """Raise if the overflow flag is set (call outside ``jit``); returns self."""
        raise_if_overflow(self.overflow, "SparseTensor", force=True)
        return self

    def __repr__(self) -> str:
        batch = self.coords.shape[:-2]
        b = f"batch={batch}, " if batch else ""
        return (
            f"SparseTensor({b}capacity={self.capacity}, spatial_shape={self.spatial_shape}, "
            f"irreps={self.irreps})"
        )


_to_dense = jax.jit(SparseTensor._to_dense_one)


def _check_finite(x, name: str) -> None:
    """Reject NaN / inf when the values are concrete (under jit they cannot be inspected)."""
    value = concrete_value(x)
    if value is not None and not np.all(np.isfinite(value)):
        bad = int(np.sum(~np.isfinite(value)))
        raise ValueError(f"{name}: {bad} non-finite values (NaN or inf)")


def _check_concrete_coords(coords, mask, inside, spatial_shape) -> None:
    """Validate coordinates eagerly when their values are known (no-op under jit)."""
    c, m, ins = concrete_value(coords), concrete_value(mask), concrete_value(inside)
    if c is None or m is None or ins is None:
        return
    bad = m & ~ins
    if bad.any():
        raise ValueError(
            f"coords: {int(bad.sum())} active rows lie outside spatial_shape {spatial_shape} "
            f"(first: {c[bad][0].tolist()})"
        )
    act = c[m]
    if len(np.unique(act, axis=0)) != len(act):
        raise ValueError("coords: duplicate coordinates among active rows (voxelize merges them)")
