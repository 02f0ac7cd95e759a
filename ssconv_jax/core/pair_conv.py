"""The "gather_scatter" dataflow: per kernel offset, gather -> GEMM -> sorted scatter-add over
the offset's compacted pair list, visiting only the chunks that hold valid pairs.

Pair lists have a static length (the rulebook's ``pair_capacity``) but hold ``counts[o]`` valid
pairs first (valid output rows ascending). The loop over an offset's list runs over chunks of
q pairs up to ``ceil(counts[o] / q)``: a trip count measured from the rulebook at run time, so
the padding of a list costs at most one partial chunk instead of its whole static length (on
object surfaces an offset's list is 30-60 % full; on the pose networks' coarse levels 8-20 %).
q is static and follows the list length and channels (:func:`chunk_rows`: one chunk of a short
list with wide channels would be mostly padding; a long list's chunks amortise the loop
overhead); :func:`chunking` selects the previous fixed ``CHUNK_ROWS``. Per output row the sum
order is the same as a full-length pass (centre first, then offsets in raster order, one GEMM
row each), so outputs are bit-identical to it whenever a list fits one chunk, and equal to
rounding otherwise (GEMMs of another shape may round differently). A submanifold rulebook lists
only the offsets before the centre; each list is read a second time swapped (inputs and outputs
exchanged) for its mirror offset, whose output rows need not ascend, so those scatters go
without the sorted hint (on XLA:CPU the hint made no measurable difference).

A data-dependent trip count is a ``while_loop``, which reverse-mode autodiff cannot go through,
so the op has a custom VJP whose backward pass runs the same chunked loops (feature gradient:
gather the output cotangent, GEMM with the transposed kernel slice, scatter-add into the input
rows; kernel gradient: gathered inputs^T @ gathered cotangent, summed over chunks).

A stacked batch (B, rows, C) is folded into the rows (sample b's rows start at b * rows) and its
per-sample lists are merged per offset, so one loop covers the batch instead of a vmapped one
whose data-dependent loops would run to the largest sample with masked updates. (A rulebook
built folded, ``rulebook.Rulebook.folded``, holds the merged lists already, and its sites as
the centre's list, ``Rulebook.rows``: ``conv.py`` passes them to :func:`pair_conv` directly.)
"""

from __future__ import annotations

import contextlib
import functools
import math

import jax
import jax.numpy as jnp

__all__ = ["CHUNKINGS", "CHUNK_ROWS", "chunk_rows", "chunking", "current_chunking", "gather_rows",
           "pair_conv", "pair_conv_batched"]

#: The largest chunk, and the one chunk size of ``chunking("fixed")`` (the only one before the
#: adaptive rule): 4096 measured 2.2-2.5x faster than the full-length pass on 104k surface
#: sites at 32 / 64 channels.
CHUNK_ROWS = 4096
#: Smallest chunk of the adaptive rule.
MIN_CHUNK_ROWS = 32
#: Cost model of the adaptive rule (XLA:CPU): one loop iteration costs about as much as this
#: many multiply-adds, a pair row about c_in * c_out + ROW_MOVE_MACS * (c_in + c_out) (GEMM row,
#: gather and scatter), and an offset's list is assumed LIST_FILL full (the demo's lists are
#: 8-49 % full). Fitted to forward + backward timings of the instance demo's 12 rulebooks.
ITERATION_MACS = 150_000
ROW_MOVE_MACS = 4
LIST_FILL = 0.25
#: Most chunks the "auto" rule gives a list: on 104k-row lists at 32 / 64 channels 4096-row
#: chunks were 5-12 % faster than the model's 2048 / 1024.
MAX_CHUNKS_PER_LIST = 16
#: Chunking policies: "auto" = :func:`chunk_rows`, "fixed" = CHUNK_ROWS for every list.
CHUNKINGS = ("auto", "fixed")
_CHUNKING = ["auto"]


def chunk_rows(P: int, c_in: int, c_out: int, backend: str | None = None) -> int:
    """Chunk size of the "auto" policy for a list of static length ``P`` at (c_in, c_out).

    Expected cost per offset with n valid pairs: (n / q + 1/2) iterations of
    (ITERATION_MACS + q * row) (the last chunk is half padding on average), minimal at
    q* = sqrt(2 n ITERATION_MACS / row); n is taken as LIST_FILL * P and q* rounded to a power of
    two. Small lists with wide channels (coarse levels) get small chunks: a 4096-row chunk there
    computes mostly padding. Long lists keep at most MAX_CHUNKS_PER_LIST chunks (there larger
    GEMMs and scatters run faster per row than the model assumes). Clamped to
    [MIN_CHUNK_ROWS, CHUNK_ROWS] and to P. Measured on CPU only: other backends (``backend``,
    default ``jax.default_backend()``) keep CHUNK_ROWS.
    """
    backend = jax.default_backend() if backend is None else backend
    if backend != "cpu":
        return max(1, min(CHUNK_ROWS, P))
    row = c_in * c_out + ROW_MOVE_MACS * (c_in + c_out)
    best = (2.0 * max(1.0, LIST_FILL * P) * ITERATION_MACS / max(row, 1)) ** 0.5
    q = max(2 ** int(round(math.log2(max(best, 1.0)))),
            2 ** int(math.ceil(math.log2(max(P / MAX_CHUNKS_PER_LIST, 1.0)))), MIN_CHUNK_ROWS)
    return max(1, min(P, CHUNK_ROWS, q))


@contextlib.contextmanager
def chunking(policy: str):
    """Within the block, :func:`pair_conv` calls without an explicit ``chunk`` use ``policy``
    ("auto" (the default) or "fixed": every list in CHUNK_ROWS chunks, the previous behaviour,
    kept selectable for A/B measurements). Read when a function is traced: an already compiled
    function keeps the policy it was traced with. Outputs are the same to float rounding."""
    if policy not in CHUNKINGS:
        raise ValueError(f"policy: unknown {policy!r}; choose one of {CHUNKINGS}")
    _CHUNKING.append(policy)
    try:
        yield
    finally:
        _CHUNKING.pop()


def current_chunking() -> str:
    """The policy :func:`chunking` set (innermost), "auto" outside any."""
    return _CHUNKING[-1]


#: Largest stacked batch whose merge finds each position's sample by comparing with every
#: sample's start (B comparisons per position) instead of a binary search.
COMPARE_ALL_MAX_BATCH = 64


def _chunks(idx, counts, pad_value, chunk):
    """(lists padded to a multiple of the chunk, chunk size, chunks per offset (dynamic))."""
    P = idx.shape[-1]
    q = max(1, min(chunk, P))
    p_pad = -(-P // q) * q
    if p_pad != P:
        idx = jnp.pad(idx, ((0, 0), (0, p_pad - P)), constant_values=pad_value)
    n_chunks = (jnp.minimum(counts, P) + q - 1) // q
    return idx, q, n_chunks


def gather_rows(x, idx):
    """Rows x[idx] with zeros where idx is out of range (padding pairs). (Measured: appending a
    zero row and gathering / scattering with ``promise_in_bounds`` was slower, from the copies.)"""
    return x.at[idx].get(mode="fill", fill_value=0)


def _chunk_of(idx, l, j, q):
    """Chunk j (q entries) of list l of the padded lists ``idx`` (L, P')."""
    return jax.lax.dynamic_slice(idx, (l, j * q), (1, q))[0]


def _scan_plan(in_idx, out_idx, counts, kernel, submanifold, n_in, cap_out, chunk):
    """What the scan over the offsets reads: the lists padded to whole chunks (L, P'), the
    chunk size, the offsets in scan order (raster order, the centre left out if submanifold),
    their kernel slices and chunk counts, and ``pick(t, j)``, the (inputs, outputs) of chunk j
    of scan step t.

    Submanifold lists (the L = W // 2 offsets before the centre) are read twice: as listed
    for offsets 0 .. L-1 (output rows ascending), then swapped for offsets L+1 .. W-1 (offset
    W-1-l reads list l): one scan over 2L steps, selecting per chunk, so the swapped lists are
    never copied and the compiled loop is no larger than for full lists."""
    W = kernel.shape[0]
    L = in_idx.shape[0]
    ii, q, n_chunks = _chunks(in_idx, counts[:L], n_in, chunk)
    oi, _, _ = _chunks(out_idx, counts[:L], cap_out, chunk)

    if not submanifold:
        return q, tuple(range(W)), kernel, n_chunks, lambda t, j: (_chunk_of(ii, t, j, q),
                                                                   _chunk_of(oi, t, j, q))
    offsets = tuple(range(L)) + tuple(range(L + 1, W))

    def pick(t, j):
        first = t < L
        l = jnp.where(first, t, 2 * L - 1 - t)
        a, b = _chunk_of(ii, l, j, q), _chunk_of(oi, l, j, q)
        # the swapped lists' padding (inputs cap_out == n_in, outputs n_in) still clips / drops
        return jnp.where(first, a, b), jnp.where(first, b, a)

    ks = jnp.concatenate([kernel[:L], kernel[L + 1:]])
    return q, offsets, ks, jnp.concatenate([n_chunks, n_chunks[::-1]]), pick


def _centre_chunks(rows, counts, kernel, chunk, none):
    """A submanifold centre's list of rows ``rows`` (n,) (padding: ``none``, past the last row)
    as (chunk size, padded rows (1, n'), chunks to visit (dynamic), the centre's kernel slice)."""
    centre = kernel.shape[0] // 2
    ri, q, n = _chunks(rows[None], counts[centre][None], none, chunk)
    return q, ri, n[0], kernel[centre]


def _forward(features, kernel, in_idx, out_idx, counts, out_mask, centre_rows, submanifold,
             cap_out, chunk):
    q, offsets, ks, trips, pick = _scan_plan(in_idx, out_idx, counts, kernel, submanifold,
                                             features.shape[0], cap_out, chunk)
    if submanifold and centre_rows is not None:
        # the centre over its listed rows only (the sites): the other rows stay zero
        qc, ri, n_c, k_c = _centre_chunks(centre_rows, counts, kernel, chunk, cap_out)

        def centre_body(j, acc):
            r = _chunk_of(ri, 0, j, qc)
            y = features.at[r].get(mode="clip") @ k_c
            return acc.at[r].set(y, mode="drop", indices_are_sorted=True)

        out = jax.lax.fori_loop(0, n_c, centre_body,
                                jnp.zeros((cap_out, kernel.shape[-1]), features.dtype))
    elif submanifold:
        # masked here, where the loop's accumulator starts, rather than on the loop's result:
        # the result is then the output buffer, not a second (cap_out, C_out) one
        out = features @ kernel[kernel.shape[0] // 2]
        out = out if out_mask is None else jnp.where(out_mask[:, None], out, 0)
    else:
        out = jnp.zeros((cap_out, kernel.shape[-1]), features.dtype)

    def step(acc, xs):
        t, n, k = xs

        def body(j, acc):
            i_, o_ = pick(t, j)
            # padding pairs read a clipped row, whose product goes to output row cap_out, which
            # the scatter drops (cheaper than filling zeros: ~5 % of the conv at 32 channels)
            y = features.at[i_].get(mode="clip") @ k
            # the swapped lists' output rows need not ascend (on XLA:CPU the hint made no
            # measurable difference)
            return acc.at[o_].add(y, mode="drop", indices_are_sorted=not submanifold)

        return jax.lax.fori_loop(0, n, body, acc), None

    # a scan keeps compile time flat in W and reads the (L, P) lists in place
    steps = jnp.arange(len(offsets), dtype=jnp.int32)
    out, _ = jax.lax.scan(step, out, (steps, trips, ks))
    return out


def _backward(features, kernel, in_idx, out_idx, counts, out_mask, centre_rows, submanifold, g,
              chunk):
    n_in, cap_out = features.shape[0], g.shape[0]
    q, offsets, ks, trips, pick = _scan_plan(in_idx, out_idx, counts, kernel, submanifold, n_in,
                                             cap_out, chunk)
    d_kernel = jnp.zeros_like(kernel)
    if submanifold and centre_rows is not None:
        qc, ri, n_c, k_c = _centre_chunks(centre_rows, counts, kernel, chunk, cap_out)

        def centre_body(j, carry):
            d_f, d_k = carry
            r = _chunk_of(ri, 0, j, qc)
            g_ = gather_rows(g, r)
            d_f = d_f.at[r].set(g_ @ k_c.T, mode="drop", indices_are_sorted=True)
            return d_f, d_k + gather_rows(features, r).T @ g_

        d_feat, d_c = jax.lax.fori_loop(0, n_c, centre_body,
                                        (jnp.zeros_like(features), jnp.zeros_like(k_c)))
        d_kernel = d_kernel.at[kernel.shape[0] // 2].set(d_c)
    elif submanifold:
        centre = kernel.shape[0] // 2
        # the forward's mask (the pairs read valid output rows only)
        g_c = g if out_mask is None else jnp.where(out_mask[:, None], g, 0)
        d_feat = g_c @ kernel[centre].T
        d_kernel = d_kernel.at[centre].set(features.T @ g_c)
    else:
        d_feat = jnp.zeros_like(features)

    def step(d_feat, xs):
        t, n, k = xs

        def body(j, carry):
            d_f, d_k = carry
            i_, o_ = pick(t, j)
            g_ = gather_rows(g, o_)  # padding rows read zeros
            d_f = d_f.at[i_].add(g_ @ k.T, mode="drop")  # input rows are not sorted
            return d_f, d_k + gather_rows(features, i_).T @ g_

        d_feat, d_k = jax.lax.fori_loop(0, n, body, (d_feat, jnp.zeros_like(k)))
        return d_feat, d_k

    steps = jnp.arange(len(offsets), dtype=jnp.int32)
    d_feat, d_ks = jax.lax.scan(step, d_feat, (steps, trips, ks))
    return d_feat, d_kernel.at[jnp.asarray(offsets)].set(d_ks)


@functools.partial(jax.custom_vjp, nondiff_argnums=(7, 8, 9))
def _pair_conv(features, kernel, in_idx, out_idx, counts, out_mask, centre_rows, submanifold,
               cap_out, chunk):
    return _forward(features, kernel, in_idx, out_idx, counts, out_mask, centre_rows,
                    submanifold, cap_out, chunk)


def _pair_conv_fwd(features, kernel, in_idx, out_idx, counts, out_mask, centre_rows,
                   submanifold, cap_out, chunk):
    out = _forward(features, kernel, in_idx, out_idx, counts, out_mask, centre_rows,
                   submanifold, cap_out, chunk)
    return out, (features, kernel, in_idx, out_idx, counts, out_mask, centre_rows)


def _pair_conv_bwd(submanifold, cap_out, chunk, res, g):
    features, kernel, in_idx, out_idx, counts, out_mask, centre_rows = res
    d_feat, d_kernel = _backward(features, kernel, in_idx, out_idx, counts, out_mask,
                                 centre_rows, submanifold, g, chunk)
    # integer lists and rows, bool mask: no cotangent
    return d_feat, d_kernel, None, None, None, None, None


_pair_conv.defvjp(_pair_conv_fwd, _pair_conv_bwd)


def pair_conv(features, kernel, in_idx, out_idx, counts, *, submanifold: bool, cap_out: int,
              chunk: int | str | None = None, out_mask=None, centre_rows=None):
    """out (cap_out, C_out) = sum over offsets o and valid pairs (i, p) of features[i] @ kernel[o]
    scattered to row p.

    features (n_in, C_in); kernel (W, C_in, C_out) in the features' dtype; in_idx / out_idx
    (L, P) int32 compacted pair lists of a rulebook (``rulebook.Rulebook``: valid pairs first,
    output rows ascending, padding n_in / cap_out); counts (W,) int32 valid pairs per offset
    (may exceed P on overflow: only P are used; the first L are read). ``submanifold``
    (n_in == cap_out): the centre offset is the identity, done as one matmul over all rows, and
    the lists are those of the L = W // 2 offsets before it, each also read swapped for its
    mirror offset W-1-o; otherwise L = W. ``out_mask`` (cap_out,) bool (optional, submanifold):
    the output sites; the centre's matmul is zeroed on the other rows, which no pair reaches,
    so they come out as zeros (without it, a non-site row holds its centre product; other
    rulebooks' non-site rows are zero either way, since only output sites have pairs).
    ``centre_rows`` (n,) int32 (optional, submanifold; replaces ``out_mask``): the output
    sites ascending, then padding (>= cap_out), ``counts[W // 2]`` of them valid (a folded
    rulebook's ``rows``): the centre is then done for these rows only, in chunks like the
    other offsets (gather, GEMM, scatter into zeros), instead of a matmul over all rows; the
    other rows are zero. Worth it where most rows are padding (a stacked batch).
    ``chunk``: pairs per loop iteration, or a policy of :data:`CHUNKINGS` (None: the one of
    :func:`chunking`, "auto" by default); any choice gives the same result to float rounding.
    """
    W = kernel.shape[0]
    L = W // 2 if submanifold else W
    if in_idx.shape[0] != L:
        which = "submanifold: those before the centre" if submanifold else "all of them"
        raise ValueError(f"in_idx lists {in_idx.shape[0]} offsets; a {W}-offset kernel needs "
                         f"{L} ({which})")
    chunk = current_chunking() if chunk is None else chunk
    if chunk == "fixed":
        chunk = CHUNK_ROWS
    elif chunk == "auto":
        chunk = chunk_rows(in_idx.shape[-1], kernel.shape[-2], kernel.shape[-1])
    elif isinstance(chunk, str):
        raise ValueError(f"chunk: unknown policy {chunk!r}; choose one of {CHUNKINGS} or an int")
    return _pair_conv(features, kernel, in_idx, out_idx, counts, out_mask, centre_rows,
                      bool(submanifold), int(cap_out), chunk)


def pair_conv_batched(features, kernel, in_idx, out_idx, counts, *, submanifold: bool,
                      cap_out: int, chunk: int | str | None = None, out_mask=None):
    """:func:`pair_conv` on a stacked batch: features (B, n_in, C_in), lists (B, L, P), counts
    (B, W), out_mask (B, cap_out) or None; returns (B, cap_out, C_out), each sample equal to
    its own :func:`pair_conv` to rounding (the GEMMs over the folded rows have another shape;
    on XLA:CPU they may round differently).

    The batch is folded into the rows and each offset's per-sample valid prefixes are merged
    into one list (sample b's pairs at positions sum_{b' < b} counts[b', o] + j, still
    ascending in the folded output rows), so padding costs at most one chunk per offset.
    """
    B, n_in, c_in = features.shape
    ins, outs, totals = merge_batch(in_idx, out_idx, counts, n_in, cap_out)
    mask = None if out_mask is None else out_mask.reshape(B * cap_out)
    out = pair_conv(features.reshape(B * n_in, c_in), kernel, ins, outs, totals,
                    submanifold=submanifold, cap_out=B * cap_out, chunk=chunk, out_mask=mask)
    return out.reshape(B, cap_out, -1)


def merge_batch(in_idx, out_idx, counts, n_in: int, cap_out: int):
    """Per-sample pair lists (B, L, P) -> one list per listed offset over the folded rows
    (L, B * P): sample b's valid pairs at positions sum_{b' < b} counts[b, o] + j, rows shifted
    by b * n_in (inputs) and b * cap_out (outputs); counts (B, W >= L) per offset (the first L
    are the lists'); returns (in, out, valid pairs per list (L,))."""
    B, W, P = in_idx.shape  # W: the number of lists here
    cnt = jnp.minimum(counts[:, :W], P).T  # (W, B)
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
