"""A stacked batch folded into one SparseTensor, and features brought back.

A stacked batch (B, N) pads every sample to the largest (on object surfaces over half of the
B * N rows), and with static shapes every op pays for those rows. :func:`fold_batch` puts the
batch into one SparseTensor that holds only its active rows: sample b's sites at
x + b * S (S = X + gap rounded up to a multiple of ``align``), the valid rows packed in sample
order (so in key order where every sample's rows are), with a row capacity of its own: measured
from the batch when its mask is concrete (the active rows rounded up), given under ``jit``.
:meth:`BatchFold.unfold` puts features on the same sites back into the stacked rows.
Measured in ``benchmarks/conv_layer.py`` (``stacked/folded``: fold, convolve, unfold).

What runs on a folded tensor as on each sample:
- submanifold convs with windows up to 2 * gap + 1 wide (the empty slabs keep them from
  reaching across);
- norms over the batch (their statistics cover the same rows as on the stacked batch, summed
  in another order) and gates;
- poolings whose strides multiply to a divisor of ``align`` (their blocks then line up with
  each sample's own).
A dilating conv does not: it adds sites in the gaps, where each sample's own grid would have
ended, and neighbouring samples' sites can meet there.

Both moves are row gathers whose index maps invert each other, so their gradients are the other
gather (no scatter-add, which is slow on XLA:CPU).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.common.config import check_min_int
from ssconv_jax.core.checks import as_irreps, check_capacity, concrete_value, raise_if_overflow
from ssconv_jax.core.keys import EMPTY_KEY, prefix_count
from ssconv_jax.core.sparse import SparseTensor

__all__ = ["BatchFold", "fold_batch"]

#: A measured capacity is the batch's active rows rounded up to a multiple of this.
CAPACITY_MULTIPLE = 256


@jax.custom_vjp
def _take_rows(x, rows, inverse):
    """x[rows] (zero rows where ``rows`` is out of range), for ``rows`` / ``inverse`` index maps
    that invert each other where in range (inverse[rows[j]] = j, and no other row maps to j):
    then the transpose of this gather is the gather by ``inverse``."""
    return x.at[rows].get(mode="fill", fill_value=0)


def _take_rows_fwd(x, rows, inverse):
    return _take_rows(x, rows, inverse), (rows, inverse)


def _take_rows_bwd(res, g):
    rows, inverse = res
    return _take_rows(g, inverse, rows), None, None


_take_rows.defvjp(_take_rows_fwd, _take_rows_bwd)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BatchFold:
    """Where the rows of a stacked batch went in its folded tensor (a pytree).

    ``rows`` (B, N) int32: each stacked row's row in the folded tensor (``capacity`` on padding);
    ``sources`` (capacity,) int32: the stacked row (b * N + i) of each folded row (B * N past
    the active ones); ``stacked``: the batch that was folded (its sites are those of
    :meth:`unfold`'s output); ``capacity``: the folded tensor's rows.
    """

    rows: jax.Array
    sources: jax.Array
    stacked: SparseTensor
    capacity: int = dataclasses.field(metadata=dict(static=True))

    def unfold(self, folded: SparseTensor) -> SparseTensor:
        """The stacked batch with the features of ``folded``, a tensor on the folded sites (the
        output of :func:`fold_batch` or of ops that keep its sites: submanifold convs, norms,
        gates); padding rows get zeros. Its overflow flags add the folded tensor's."""
        if folded.capacity != self.capacity or folded.features.ndim != 2:
            raise ValueError(f"folded: expected a tensor of {self.capacity} rows on the folded "
                             f"sites, got features of shape {folded.features.shape} (unfold "
                             "only what keeps the sites: fold again after a dilating conv or a "
                             "pooling)")
        features = _take_rows(folded.features, self.rows.reshape(-1), self.sources)
        features = features.reshape(self.rows.shape + features.shape[-1:])
        return self.stacked.replace(features=features, irreps=folded.irreps,
                                    overflow=self.stacked.overflow | folded.overflow)


def fold_batch(st: SparseTensor, capacity: int | None = None, gap: int = 1, align: int = 8):
    """Fold a stacked batch ``st`` (B, N) into one SparseTensor (see the module docstring).

    ``capacity``: rows of the folded tensor; None measures it (the active rows rounded up to
    CAPACITY_MULTIPLE), which needs a concrete mask (give it under ``jit``). Rows past it are
    dropped and flagged (overflow; CapacityOverflowError when concrete). ``gap`` >= 1: empty
    x-slabs between samples, at least (kernel_size - 1) / 2 of the widest window used on it.
    ``align`` >= 1: sample b starts at x = b * S, S = X + gap rounded up to a multiple of it
    (the default 8 lines up three stride-2 poolings). Returns (folded tensor,
    :class:`BatchFold`); its grid is (B * S, Y, Z).
    """
    if st.coords.ndim != 3:
        raise ValueError(f"st: expected a stacked batch with coords (B, N, 3), got coords of "
                         f"shape {st.coords.shape}")
    check_min_int("gap", gap, 1)
    check_min_int("align", align, 1)
    B = st.coords.shape[0]
    X, Y, Z = st.spatial_shape
    shape = (B * (-(-(X + gap) // align) * align), Y, Z)
    if int(np.prod(shape, dtype=np.int64)) >= EMPTY_KEY:
        raise ValueError(f"st: {B} samples of {st.spatial_shape} fold into a grid {shape} too "
                         "large for int32 keys; fold fewer samples at a time")
    if capacity is None:
        active = concrete_value(jnp.sum(st.mask))
        if active is None:
            raise ValueError("capacity: needed under jit (a static number of rows, at least the "
                             "batch's active rows); None measures it from a concrete batch")
        capacity = max(1, -(-int(active) // CAPACITY_MULTIPLE)) * CAPACITY_MULTIPLE
    capacity = check_capacity(capacity)
    folded, rows, sources = _fold(st, capacity, shape)
    raise_if_overflow(folded.overflow, "fold_batch")
    return folded, BatchFold(rows, sources, st, capacity)


@functools.partial(jax.jit, static_argnums=(1, 2))
def _fold(st: SparseTensor, capacity: int, shape):
    B, N = st.coords.shape[:2]
    mask = st.mask.reshape(B * N)
    pos = prefix_count(mask) - 1  # each active row's place among the active rows
    rows = jnp.where(mask & (pos < capacity), pos, capacity)
    sources = jnp.full((capacity + 1,), B * N, jnp.int32).at[rows].set(
        jnp.arange(B * N, dtype=jnp.int32), mode="promise_in_bounds")[:capacity]
    valid = sources < B * N
    shift = jnp.arange(B, dtype=jnp.int32)[:, None, None] * jnp.asarray([shape[0] // B, 0, 0],
                                                                         jnp.int32)
    coords = (st.coords.astype(jnp.int32) + shift).reshape(B * N, 3)
    coords = jnp.where(valid[:, None], coords[jnp.minimum(sources, B * N - 1)],
                       jnp.asarray(shape, jnp.int32))
    features = _take_rows(st.features.reshape(B * N, -1), sources, rows)
    overflow = jnp.any(st.overflow) | (jnp.sum(mask) > capacity)
    folded = SparseTensor(coords, features, valid, overflow, as_irreps(st.irreps), shape)
    return folded, rows.reshape(B, N), sources
