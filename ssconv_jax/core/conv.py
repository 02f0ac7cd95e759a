"""Sparse convolution: gather -> matmul -> scatter-add over a rulebook's pairs.

Dataflows (same result; pick with ``dataflow=``):

- ``"gather_scatter"`` (default): per offset, gather the compacted input rows, one GEMM with
  that offset's (C_in, C_out) slice, one sorted scatter-add into the output rows, in chunks up
  to the offset's measured pair count (``pair_conv.py``: padding costs at most one chunk, whose
  size follows the list length and channels, ``pair_conv.chunk_rows``; a stacked batch is
  folded into the rows, and a rulebook built folded (``Rulebook.folded``) already holds one
  list per offset over the folded rows). Submanifold rulebooks do the centre offset as a plain
  matmul (no gather, no scatter; folded ones as a list of their sites, ``Rulebook.rows``, which
  skips the padding rows) and list only the offsets before it, each list read a second time
  swapped for its mirror offset (``Rulebook``).
- ``"segment_sum"``: all offsets gathered at once, one batched GEMM, one ``segment_sum``.
- ``"table"``: gather the dense (cap_out, W) neighbour table into (cap_out, W * C_in) and do a
  single GEMM against the reshaped kernel (no scatter; wasteful where neighbours are sparse).

- ``"auto"``: per rulebook kind, the dataflow of :data:`AUTO_DATAFLOWS`: since the chunked
  ``pair_conv`` (issue 16) ``"gather_scatter"`` for both. On the instance demo's network (batch
  16 / 32 of 256-point clouds, forward + backward) it took 0.379 / 0.613 s per training step
  against 0.412 / 0.742 s with ``"table"`` on the submanifold convs (the previous choice), same
  loss; benchmarks/README.md.

Measured choices live in ``benchmarks/conv_layer.py``.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from ssconv_jax.core.checks import as_irreps
from ssconv_jax.core.pair_conv import current_chunking, gather_rows, pair_conv, pair_conv_batched
from ssconv_jax.core.rulebook import Rulebook, conv_rulebook
from ssconv_jax.core.sparse import SparseTensor

__all__ = ["DATAFLOWS", "apply_rulebook", "sparse_conv"]

DATAFLOWS = ("gather_scatter", "segment_sum", "table")
DEFAULT_DATAFLOW = "gather_scatter"
AUTO_DATAFLOW = "auto"  # per rulebook: see the module docstring
#: what "auto" runs, by rulebook kind (the one home of the choice)
AUTO_DATAFLOWS = {"submanifold": "gather_scatter", "dilating": "gather_scatter"}


#: Bytes of one gathered block of the "table" dataflow: (rows, W * C_in) with rows chosen so
#: the block stays in cache (about 300 rows at 27 x 64 channels in f32) instead of
#: materialising the whole (cap_out, W * C_in) gather.
TABLE_BLOCK_BYTES = 2**21


def _check(features, rulebook: Rulebook, kernel):
    """Validate shapes; return (features, kernel (W, C_in, C_out)) in their common dtype."""
    W = rulebook.num_offsets
    c_in, c_out = kernel.shape[-2], kernel.shape[-1]
    kernel = kernel.reshape(W, c_in, c_out)
    if features.shape[-1] != c_in:
        raise ValueError(f"features has {features.shape[-1]} channels, kernel expects {c_in}")
    if features.shape[-2] != rulebook.in_capacity:
        raise ValueError(
            f"features has {features.shape[-2]} rows, rulebook was built for "
            f"{rulebook.in_capacity}"
        )
    dtype = jnp.result_type(features.dtype, kernel.dtype)
    return features.astype(dtype), kernel.astype(dtype)


def _table(rows, neighbors, kernel):
    """out[p] = sum_o rows[neighbors[p, o]] @ kernel[o]; ``rows`` ends with a zero row that the
    "none" entries point at (indices past the end clip onto it).

    Gathers and multiplies a block of output rows (``TABLE_BLOCK_BYTES`` of gathered input) per
    ``lax.map`` step, so the block is consumed by the GEMM while it is still in cache.
    """
    n_out, W = neighbors.shape
    c_in = rows.shape[-1]
    k2 = kernel.reshape(W * c_in, kernel.shape[-1])
    bs = max(1, min(n_out, TABLE_BLOCK_BYTES // (W * c_in * rows.dtype.itemsize)))
    n_blk = -(-n_out // bs)
    nb = jnp.pad(neighbors, ((0, n_blk * bs - n_out), (0, 0)), constant_values=rows.shape[0] - 1)

    def block(idx):
        return rows.at[idx].get(mode="clip").reshape(bs, W * c_in) @ k2

    out = jax.lax.map(block, nb.reshape(n_blk, bs, W))
    return out.reshape(n_blk * bs, -1)[:n_out]


def _table_batched(features, rulebook: Rulebook, kernel):
    """The "table" dataflow on a stacked batch, flattened: the batch index is folded into the
    row index (sample b's rows start at b * (cap_in + 1), its last row is zero), so one blocked
    gather + GEMM covers the whole batch instead of a vmapped one."""
    features, kernel = _check(features, rulebook, kernel)
    B, n_in, c_in = features.shape
    rows = jnp.concatenate([features, jnp.zeros((B, 1, c_in), features.dtype)], axis=1)
    shift = (jnp.arange(B, dtype=jnp.int32) * (n_in + 1))[:, None, None]
    nbr = jnp.minimum(rulebook.neighbors, n_in) + shift  # (B, cap_out, W), none -> zero row
    cap_out = nbr.shape[1]
    out = _table(rows.reshape(B * (n_in + 1), c_in), nbr.reshape(B * cap_out, -1), kernel)
    return jnp.where(rulebook.out_mask[..., None], out.reshape(B, cap_out, -1), 0)


def _segment_sum(rows, rulebook: Rulebook, kernel, cap_out: int, lists_shape=None):
    """The "segment_sum" dataflow: the lists of all offsets (``Rulebook.offset_lists``, viewed
    as ``lists_shape`` (W, P') if given: a folded batch) gathered at once, one batched GEMM,
    one ``segment_sum``; a submanifold centre (an empty list) as a matmul."""
    ins, outs = rulebook.offset_lists()
    if lists_shape is not None:
        ins, outs = ins.reshape(lists_shape), outs.reshape(lists_shape)
    y = jnp.einsum("opc,ocd->opd", gather_rows(rows, ins), kernel).reshape(-1, kernel.shape[-1])
    out = jax.ops.segment_sum(y, outs.reshape(-1), num_segments=cap_out + 1)[:cap_out]
    return out + rows @ kernel[kernel.shape[0] // 2] if rulebook.submanifold else out


def apply_rulebook(features, rulebook: Rulebook, kernel, dataflow: str = DEFAULT_DATAFLOW,
                   chunk: int | str | None = None):
    """Output features (cap_out, C_out) of features (cap_in, C_in) through ``rulebook``.

    ``kernel`` is (W, C_in, C_out) or (s, s, s, C_in, C_out); offset o of the rulebook uses
    kernel[o] (raster order). Rows that are not output sites come out as zeros. ``chunk``: the
    "gather_scatter" chunking (``pair_conv.pair_conv``; None: the policy of
    ``pair_conv.chunking`` when this is called, "auto" by default).
    """
    return _apply_rulebook(features, rulebook, kernel, dataflow,
                           current_chunking() if chunk is None else chunk)


def _apply_folded(features, rulebook: Rulebook, kernel, dataflow: str, chunk):
    """A rulebook built with the batch folded (``Rulebook.folded``): features (..., n_in, C_in)
    as (B * n_in, C_in) rows, through the lists over the folded rows as built (no merge)."""
    batch, n_in = features.shape[:-2], features.shape[-2]
    if batch != rulebook.counts.shape[:-1] or math.prod(batch) != rulebook.folded:
        raise ValueError(f"features has batch shape {batch}; the rulebook's pair lists fold a "
                         f"batch of {rulebook.folded} samples (it cannot be sliced or vmapped "
                         "per sample): pass the whole batch, or build the rulebook under "
                         "rulebook.build_policy('vmapped')")
    if dataflow == "table":
        flat = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[len(batch):]), rulebook)
        out = _table_batched(features.reshape(-1, n_in, features.shape[-1]), flat, kernel)
        return out.reshape(*batch, n_in, -1)
    features, kernel = _check(features, rulebook, kernel)
    L, B, P = rulebook.num_lists, int(math.prod(batch)), rulebook.pair_capacity
    rows = features.reshape(B * n_in, -1)
    ins, outs = rulebook.in_idx.reshape(L, B * P), rulebook.out_idx.reshape(L, B * P)
    counts = jnp.sum(rulebook.counts.reshape(B, -1), axis=0)
    if dataflow == "gather_scatter":  # zero off the sites: the centre is done for them only
        out = pair_conv(rows, kernel, ins, outs, counts, submanifold=True, cap_out=B * n_in,
                        chunk=chunk, centre_rows=rulebook.rows.reshape(B * n_in))
        return out.reshape(*batch, n_in, -1)
    if dataflow == "segment_sum":
        out = _segment_sum(rows, rulebook, kernel, B * n_in, (rulebook.num_offsets, B * P))
    else:
        raise ValueError(f"dataflow must be one of {DATAFLOWS + (AUTO_DATAFLOW,)}, got {dataflow!r}")
    return jnp.where(rulebook.out_mask[..., None], out.reshape(*batch, n_in, -1), 0)


@functools.partial(jax.jit, static_argnames=("dataflow", "chunk"))
def _apply_rulebook(features, rulebook: Rulebook, kernel, dataflow: str, chunk):
    if dataflow == AUTO_DATAFLOW:
        dataflow = AUTO_DATAFLOWS["submanifold" if rulebook.submanifold else "dilating"]
    if rulebook.folded:
        return _apply_folded(features, rulebook, kernel, dataflow, chunk)
    if features.ndim > 3:  # several batch axes: vmap down to one
        return jax.vmap(lambda f, rb: _apply_rulebook(f, rb, kernel, dataflow, chunk))(
            features, rulebook)
    if features.ndim == 3:  # stacked batch, shared kernel: fold the batch into the rows
        if dataflow == "table":
            return _table_batched(features, rulebook, kernel)
        if dataflow == "gather_scatter":
            features, kernel = _check(features, rulebook, kernel)
            return pair_conv_batched(features, kernel, rulebook.in_idx, rulebook.out_idx,
                                     rulebook.counts, submanifold=rulebook.submanifold,
                                     cap_out=rulebook.out_capacity, chunk=chunk,
                                     out_mask=rulebook.out_mask)
        return jax.vmap(lambda f, rb: _apply_rulebook(f, rb, kernel, dataflow, chunk))(
            features, rulebook)
    features, kernel = _check(features, rulebook, kernel)
    dtype = features.dtype
    cap_out = rulebook.out_capacity
    if dataflow == "gather_scatter":  # masks its output itself
        return pair_conv(features, kernel, rulebook.in_idx, rulebook.out_idx, rulebook.counts,
                         submanifold=rulebook.submanifold, cap_out=cap_out, chunk=chunk,
                         out_mask=rulebook.out_mask)
    if dataflow == "segment_sum":
        out = _segment_sum(features, rulebook, kernel, cap_out)
    elif dataflow == "table":
        rows = jnp.concatenate([features, jnp.zeros((1, features.shape[1]), dtype)])
        out = _table(rows, rulebook.neighbors, kernel)
    else:
        raise ValueError(f"dataflow must be one of {DATAFLOWS + (AUTO_DATAFLOW,)}, got {dataflow!r}")
    return jnp.where(rulebook.out_mask[:, None], out, 0)


def sparse_conv(
    st: SparseTensor,
    kernel,
    mode: str = "submanifold",
    out_capacity: int | None = None,
    *,
    rulebook: Rulebook | None = None,
    irreps_out=None,
    dataflow: str = DEFAULT_DATAFLOW,
) -> SparseTensor:
    """Sparse convolution of ``st`` with a dense kernel (s, s, s, C_in, C_out) (DHWIO).

    Equals ``lax.conv_general_dilated(st.to_dense()[None], kernel, (1, 1, 1), "SAME",
    dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))`` at the output sites: the input's active
    sites (``mode="submanifold"``) or every site within the kernel's reach of an active input
    (``mode="dilating"``, at most ``out_capacity`` of them, default the input capacity).
    Pass a prebuilt ``rulebook`` to reuse one across layers. ``irreps_out`` labels the output
    channels (default ``C_out x 0e``). Works on a stacked batch (leading axis) as well.
    """
    kernel = jnp.asarray(kernel)
    if kernel.ndim != 5 or kernel.shape[0] != kernel.shape[1] or kernel.shape[1] != kernel.shape[2]:
        raise ValueError(f"kernel must have shape (s, s, s, C_in, C_out), got {kernel.shape}")
    if kernel.shape[3] != st.irreps.dim:
        raise ValueError(
            f"kernel expects {kernel.shape[3]} input channels, st has irreps {st.irreps} "
            f"(dim {st.irreps.dim})"
        )
    irreps_out = as_irreps(f"{kernel.shape[-1]}x0e" if irreps_out is None else irreps_out,
                           "irreps_out")
    if irreps_out.dim != kernel.shape[-1]:
        raise ValueError(f"irreps_out {irreps_out} has dim {irreps_out.dim}, kernel outputs "
                         f"{kernel.shape[-1]} channels")
    if rulebook is None:
        rulebook = conv_rulebook(st, kernel.shape[0], mode, out_capacity)
    elif rulebook.window != kernel.shape[0]:
        raise ValueError(f"rulebook window {rulebook.window} != kernel size {kernel.shape[0]}")
    out = apply_rulebook(st.features, rulebook, kernel, dataflow)
    result = rulebook.output_tensor(out, irreps_out, zero_padding=False)  # zero already
    return result.replace(overflow=result.overflow | st.overflow)
