"""The "gather_scatter" dataflow: per kernel offset, gather -> GEMM -> sorted scatter-add over
the offset's compacted pair list, visiting only the chunks that hold valid pairs.

Pair lists have a static length (the rulebook's ``pair_capacity``) but hold ``counts[o]`` valid
pairs first (valid output rows ascending). The loop over an offset's list runs over chunks of
``CHUNK_ROWS`` pairs up to ``ceil(counts[o] / CHUNK_ROWS)``: a trip count measured from the
rulebook at run time, so the padding of a list costs at most one partial chunk instead of its
whole static length (on object surfaces an offset's list is 30-60 % full). Per output row the
sum order is the same as a full-length pass (centre first, then offsets in raster order, one
GEMM row each), so outputs are bit-identical to it.

A data-dependent trip count is a ``while_loop``, which reverse-mode autodiff cannot go through,
so the op has a custom VJP whose backward pass runs the same chunked loops (feature gradient:
gather the output cotangent, GEMM with the transposed kernel slice, scatter-add into the input
rows; kernel gradient: gathered inputs^T @ gathered cotangent, summed over chunks).

A stacked batch (B, rows, C) is folded into the rows (sample b's rows start at b * rows) and its
per-sample lists are merged per offset, so one loop covers the batch instead of a vmapped one
whose data-dependent loops would run to the largest sample with masked updates.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

__all__ = ["CHUNK_ROWS", "pair_conv", "pair_conv_batched"]

#: Pairs per chunk: large enough that the per-chunk GEMM and scatter dominate the loop overhead,
#: small enough that a list's last partial chunk wastes little (4096 measured 2.2-2.5x faster
#: than the full-length pass on 104k surface sites at 32 / 64 channels; other sizes not swept).
CHUNK_ROWS = 4096


#: Largest stacked batch whose merge finds each position's sample by comparing with every
#: sample's start (B comparisons per position) instead of a binary search.
COMPARE_ALL_MAX_BATCH = 64


def _chunks(idx, counts, pad_value):
    """(lists padded to a multiple of the chunk, chunk size, chunks per offset (dynamic))."""
    P = idx.shape[-1]
    q = max(1, min(CHUNK_ROWS, P))
    p_pad = -(-P // q) * q
    if p_pad != P:
        idx = jnp.pad(idx, ((0, 0), (0, p_pad - P)), constant_values=pad_value)
    n_chunks = (jnp.minimum(counts, P) + q - 1) // q
    return idx, q, n_chunks


def _gather(x, idx):
    """Rows x[idx] with zeros where idx is out of range (padding pairs). (Measured: appending a
    zero row and gathering / scattering with ``promise_in_bounds`` was slower, from the copies.)"""
    return x.at[idx].get(mode="fill", fill_value=0)


def _forward(features, kernel, in_idx, out_idx, counts, offsets, centre, cap_out):
    n_in = features.shape[0]
    ii, q, n_chunks = _chunks(in_idx, counts, n_in)
    oi, _, _ = _chunks(out_idx, counts, cap_out)
    if centre is not None:
        out = features @ kernel[centre]
    else:
        out = jnp.zeros((cap_out, kernel.shape[-1]), features.dtype)

    def step(acc, xs):
        i_o, o_o, n, k = xs

        def body(j, acc):
            i_ = jax.lax.dynamic_slice(i_o, (j * q,), (q,))
            o_ = jax.lax.dynamic_slice(o_o, (j * q,), (q,))
            y = _gather(features, i_) @ k
            return acc.at[o_].add(y, mode="drop", indices_are_sorted=True)

        return jax.lax.fori_loop(0, n, body, acc), None

    if offsets:
        sel = jnp.asarray(offsets, jnp.int32)  # a scan keeps compile time flat in W
        out, _ = jax.lax.scan(step, out, (ii[sel], oi[sel], n_chunks[sel], kernel[sel]))
    return out


def _backward(features, kernel, in_idx, out_idx, counts, offsets, centre, g):
    n_in, cap_out = features.shape[0], g.shape[0]
    ii, q, n_chunks = _chunks(in_idx, counts, n_in)
    oi, _, _ = _chunks(out_idx, counts, cap_out)
    d_kernel = jnp.zeros_like(kernel)
    if centre is not None:
        d_feat = g @ kernel[centre].T
        d_kernel = d_kernel.at[centre].set(features.T @ g)
    else:
        d_feat = jnp.zeros_like(features)

    def step(d_feat, xs):
        i_o, o_o, n, k = xs

        def body(j, carry):
            d_f, d_k = carry
            i_ = jax.lax.dynamic_slice(i_o, (j * q,), (q,))
            o_ = jax.lax.dynamic_slice(o_o, (j * q,), (q,))
            g_ = _gather(g, o_)  # padding rows read zeros
            d_f = d_f.at[i_].add(g_ @ k.T, mode="drop")  # input rows are not sorted
            return d_f, d_k + _gather(features, i_).T @ g_

        d_feat, d_k = jax.lax.fori_loop(0, n, body, (d_feat, jnp.zeros_like(k)))
        return d_feat, d_k

    if offsets:
        sel = jnp.asarray(offsets, jnp.int32)
        d_feat, d_ks = jax.lax.scan(step, d_feat, (ii[sel], oi[sel], n_chunks[sel], kernel[sel]))
        d_kernel = d_kernel.at[sel].set(d_ks)
    return d_feat, d_kernel


@functools.partial(jax.custom_vjp, nondiff_argnums=(5, 6, 7))
def _pair_conv(features, kernel, in_idx, out_idx, counts, offsets, centre, cap_out):
    return _forward(features, kernel, in_idx, out_idx, counts, offsets, centre, cap_out)


def _pair_conv_fwd(features, kernel, in_idx, out_idx, counts, offsets, centre, cap_out):
    out = _forward(features, kernel, in_idx, out_idx, counts, offsets, centre, cap_out)
    return out, (features, kernel, in_idx, out_idx, counts)


def _pair_conv_bwd(offsets, centre, cap_out, res, g):
    features, kernel, in_idx, out_idx, counts = res
    d_feat, d_kernel = _backward(features, kernel, in_idx, out_idx, counts, offsets, centre, g)
    return d_feat, d_kernel, None, None, None  # integer pair lists: no cotangent


_pair_conv.defvjp(_pair_conv_fwd, _pair_conv_bwd)


def pair_conv(features, kernel, in_idx, out_idx, counts, *, submanifold: bool, cap_out: int):
    """out (cap_out, C_out) = sum over offsets o and valid pairs (i, p) of features[i] @ kernel[o]
    scattered to row p.

    features (n_in, C_in); kernel (W, C_in, C_out) in the features' dtype; in_idx / out_idx
    (W, P) int32 compacted pair lists (valid pairs first, output rows ascending, padding
    n_in / cap_out); counts (W,) int32 valid pairs per offset (may exceed P on overflow: only P
    are used). ``submanifold``: the centre offset is the identity, done as one matmul over all
    rows (its list is empty). Rows that are not output sites are not masked here.
    """
    W = kernel.shape[0]
    centre = W // 2 if submanifold else None
    offsets = tuple(o for o in range(W) if o != centre)
    return _pair_conv(features, kernel, in_idx, out_idx, counts, offsets, centre, int(cap_out))


def pair_conv_batched(features, kernel, in_idx, out_idx, counts, *, submanifold: bool,
                      cap_out: int):
    """:func:`pair_conv` on a stacked batch: features (B, n_in, C_in), lists (B, W, P), counts
    (B, W); returns (B, cap_out, C_out), each sample bit-identical to its own :func:`pair_conv`.

    The batch is folded into the rows and each offset's per-sample valid prefixes are merged
    into one list (sample b's pairs at positions sum_{b' < b} counts[b', o] + j, still
    ascending in the folded output rows), so padding costs at most one chunk per offset.
    """
    B, n_in, c_in = features.shape
    ins, outs, totals = merge_batch(in_idx, out_idx, counts, n_in, cap_out)
    out = pair_conv(features.reshape(B * n_in, c_in), kernel, ins, outs, totals,
                    submanifold=submanifold, cap_out=B * cap_out)
    return out.reshape(B, cap_out, -1)


def merge_batch(in_idx, out_idx, counts, n_in: int, cap_out: int):
    """Per-sample pair lists (B, W, P) -> one list per offset over the folded rows (W, B * P):
    sample b's valid pairs at positions sum_{b' < b} counts[b', o] + j, rows shifted by b * n_in
    (inputs) and b * cap_out (outputs); returns (in, out, valid pairs per offset (W,))."""
    B, W, P = in_idx.shape
    cnt = jnp.minimum(counts, P).T  # (W, B)
    start = jnp.cumsum(cnt, axis=1) - cnt  # exclusive prefix over the batch
    total = B * P
    t = jnp.arange(total, dtype=jnp.int32)
    # merged position t of offset o holds pair j = t - start[o, b] of sample b (a gather: XLA's
    # CPU scatter is several times slower per element than its gather)
    # (XLA CPU: comparing against all B starts is ~40x faster than the binary-search loop at
    # B = 32; the loop's cost grows only with log B, so it takes over for large batches)
    method = "compare_all" if B <= COMPARE_ALL_MAX_BATCH else "scan"
    b = jax.vmap(lambda s: jnp.searchsorted(s, t, side="right", method=method))(start)
    b = b.astype(jnp.int32) - 1
    o = jnp.arange(W, dtype=jnp.int32)[:, None]
    j = t[None, :] - jnp.take_along_axis(start, b, axis=1)
    totals = jnp.sum(cnt, axis=1)
    valid = t[None, :] < totals[:, None]
    flat = jnp.where(valid, (b * W + o) * P + j, 0)  # 1-D gathers (a 3-index gather is slower)
    ins = jnp.where(valid, in_idx.reshape(-1)[flat] + b * n_in, B * n_in)
    outs = jnp.where(valid, out_idx.reshape(-1)[flat] + b * cap_out, B * cap_out)
    return ins, outs, totals
