"""Sparse convolution: gather -> matmul -> scatter-add over a rulebook's pairs.

Dataflows (same result; pick with ``dataflow=``):

- ``"gather_scatter"`` (default): per offset, gather the compacted input rows, one GEMM with
  that offset's (C_in, C_out) slice, one sorted scatter-add into the output rows. Submanifold
  rulebooks do the centre offset as a plain matmul (no gather, no scatter).
- ``"segment_sum"``: all offsets gathered at once, one batched GEMM, one ``segment_sum``.
- ``"table"``: gather the dense (cap_out, W) neighbour table into (cap_out, W * C_in) and do a
  single GEMM against the reshaped kernel (no scatter; wasteful where neighbours are sparse).

Measured choices live in ``benchmarks/conv_layer.py``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from ssconv_jax._checks import as_irreps
from ssconv_jax.neighbors import Rulebook, conv_rulebook
from ssconv_jax.sparse import SparseTensor

__all__ = ["DATAFLOWS", "apply_rulebook", "sparse_conv"]

DATAFLOWS = ("gather_scatter", "segment_sum", "table")


def _gather(x, idx):
    """Rows x[idx] with zeros where idx is out of range (padding pairs)."""
    return x.at[idx].get(mode="fill", fill_value=0)


@functools.partial(jax.jit, static_argnames=("dataflow",))
def apply_rulebook(features, rulebook: Rulebook, kernel, dataflow: str = "gather_scatter"):
    """Output features (cap_out, C_out) of features (cap_in, C_in) through ``rulebook``.

    ``kernel`` is (W, C_in, C_out) or (s, s, s, C_in, C_out); offset o of the rulebook uses
    kernel[o] (raster order). Rows that are not output sites come out as zeros.
    """
    if features.ndim == 3:  # stacked batch, shared kernel
        return jax.vmap(lambda f, rb: apply_rulebook(f, rb, kernel, dataflow))(features, rulebook)
    W = rulebook.num_offsets
    c_in, c_out = kernel.shape[-2], kernel.shape[-1]
    kernel = kernel.reshape(W, c_in, c_out)
    if features.shape[-1] != c_in:
        raise ValueError(f"features has {features.shape[-1]} channels, kernel expects {c_in}")
    if features.shape[0] != rulebook.in_capacity:
        raise ValueError(
            f"features has {features.shape[0]} rows, rulebook was built for "
            f"{rulebook.in_capacity}"
        )
    cap_out = rulebook.out_capacity
    dtype = jnp.result_type(features.dtype, kernel.dtype)
    features = features.astype(dtype)
    kernel = kernel.astype(dtype)
    centre = W // 2 if rulebook.submanifold else None
    if dataflow == "gather_scatter":
        # lax.scan over offsets: one compiled body instead of W unrolled gathers / scatters
        # (compile time stays flat in W; s = 5 would otherwise unroll 125 of each).
        offsets = [o for o in range(W) if o != centre]
        sel = jnp.asarray(offsets, jnp.int32)
        out = features @ kernel[centre] if centre is not None else jnp.zeros((cap_out, c_out), dtype)

        def step(acc, xs):
            in_idx, out_idx, k = xs
            y = _gather(features, in_idx) @ k
            return acc.at[out_idx].add(y, mode="drop", indices_are_sorted=True), None

        if offsets:
            xs = (rulebook.in_idx[sel], rulebook.out_idx[sel], kernel[sel])
            out, _ = jax.lax.scan(step, out, xs)
    elif dataflow == "segment_sum":
        g = _gather(features, rulebook.in_idx)  # (W, P, C_in)
        y = jnp.einsum("opc,ocd->opd", g, kernel).reshape(-1, c_out)
        seg = rulebook.out_idx.reshape(-1)
        out = jax.ops.segment_sum(y, seg, num_segments=cap_out + 1)[:cap_out]
    elif dataflow == "table":
        g = _gather(features, rulebook.neighbors)  # (cap_out, W, C_in)
        out = g.reshape(cap_out, W * c_in) @ kernel.reshape(W * c_in, c_out)
    else:
        raise ValueError(f"dataflow must be one of {DATAFLOWS}, got {dataflow!r}")
    return jnp.where(rulebook.out_mask[:, None], out, 0)


def sparse_conv(
    st: SparseTensor,
    kernel,
    mode: str = "submanifold",
    out_capacity: int | None = None,
    *,
    rulebook: Rulebook | None = None,
    irreps_out=None,
    dataflow: str = "gather_scatter",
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
    result = rulebook.output_tensor(out, irreps_out)
    return result.replace(overflow=result.overflow | st.overflow)
