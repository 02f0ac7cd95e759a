"""Rulebooks: which input row feeds which output row through which kernel offset.

Every rule has the form  x_in = stride * x_out + d - pad  for window offsets d in {0..w-1}^3:

    convolution (stride 1, window s, pad (s-1)/2)   out(x) = sum_d K[d] f(x + d - c)
                                                     (the cross-correlation of lax.conv)
    pooling     (stride 2, window 2, pad 0)          out(x) = mean of f over the 2^3 block

Output sites are either the input sites (*submanifold*) or every site whose window reaches an
active input (*reach*: dilating convolution, pooling). Coordinates are encoded as int32 keys
(i * Y + j) * Z + k; input keys are sorted once and each (dx, dy) column of window offsets is
found with one ``searchsorted`` (then a walk along z), or, where the grid is small next to the
rows (:func:`uses_dense_lookup`), looked up in a dense grid of row indices (one scatter, one
gather: ~4x faster than the searches on object surfaces in 64^3). No hash map, static shapes
throughout, so rulebooks build under ``jit``/``vmap``.

The result holds a dense neighbour table (cap_out, w^3) and, per offset, the pairs compacted to
a static ``pair_capacity`` (valid pairs first; padding rows point past the end and are dropped),
with the number of valid pairs per offset, which the "gather_scatter" dataflow uses as its trip
count. Build it once per resolution level and pass it to every layer of that level.
Submanifold rulebooks list only the offsets before the centre: the centre is the identity,
and the offsets d and -d hold the same pairs with in / out swapped, so the conv reads each of
these lists twice (:class:`Rulebook`). Building, storing and copying half the lists, with no
search or copy for the other half, took the stacked ``sparse_conv`` incl. rulebook on 32
objects to 0.84-0.89x its time at 32 channels and 0.91-1.02x at 64, same bits
(benchmarks/README.md).

A stacked batch (B, N) of submanifold sites with B * N >= FOLD_MIN_ROWS is built *folded* (the
default, :func:`build_policy`): the batch index goes into the key (b * cells + key) and the rows
into one axis of B * N; the neighbours at the offsets before the centre are looked up for all
rows at once (the full table is only the ``neighbors`` field, which XLA drops where no conv
reads it), then a loop visits only the valid rows (in chunks of ROW_CHUNK, up to their
measured number) to compact ONE pair list per offset over the folded rows (length
B * pair_capacity) instead of one per sample: the padding rows of a stacked batch (on object
surfaces more than half of B * N) cost no compaction, and the conv runs on the lists as built,
with no merge (``Rulebook.folded``). The valid rows themselves are kept as the centre's list
(``Rulebook.rows``), so the conv's centre skips the padding rows too.
Smaller batches (the pose networks' levels) keep the vectorised build, whose compaction counts
with :func:`keys.prefix_count` and scatters 1-D (~2x faster than before). The previous build
(every sample vmapped, the original compaction) is kept as ``build_policy("vmapped")``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.core.checks import raise_if_overflow
from ssconv_jax.core.keys import (EMPTY_KEY, decode_keys, encode_keys, in_grid, prefix_count,
                                  unique_sorted_keys)
from ssconv_jax.core.sparse import SparseTensor

__all__ = [
    "Rulebook",
    "dense_row_lookup",
    "conv_rulebook",
    "pool_rulebook",
    "build_rulebook",
    "build_policy",
    "tight_pair_capacity",
    "uses_dense_lookup",
    "window_offsets",
]

#: Dense neighbour lookup (a grid of row indices instead of sorted-key searches) is used when the
#: grid has at most this many cells ...
DENSE_LOOKUP_MAX_CELLS = 2**24  # 64 MiB of int32
#: ... and at most this many cells per input row (filling the grid costs ~cells, the searches
#: ~rows * log(rows) * window^2: sparse rows in a huge grid search instead).
DENSE_LOOKUP_CELLS_PER_ROW = 256
#: Valid rows per iteration of the folded build's loop (its padding costs at most one chunk).
ROW_CHUNK = 4096
#: Fewest rows (batch x capacity) a stacked batch needs to be built folded.
FOLD_MIN_ROWS = 2 * ROW_CHUNK
#: Build policies: "folded" (default: submanifold batches folded into one set of lists, see the
#: module docstring) and "vmapped" (every sample on its own, the previous build, for A/B).
BUILD_POLICIES = ("folded", "vmapped")
_POLICY = ["folded"]


@contextlib.contextmanager
def build_policy(policy: str):
    """Within the block, rulebooks are built with ``policy`` (:data:`BUILD_POLICIES`). Read
    when :func:`build_rulebook` is called; the convolutions give the same outputs either way
    (bit-identical on this backend where the pair lists have the same length)."""
    if policy not in BUILD_POLICIES:
        raise ValueError(f"policy: unknown {policy!r}; choose one of {BUILD_POLICIES}")
    _POLICY.append(policy)
    try:
        yield
    finally:
        _POLICY.pop()


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Rulebook:
    """Pairs between the rows of an input and an output SparseTensor (a pytree).

    Arrays (one sample; vmap adds a leading batch axis)::

        neighbors  (cap_out, W) int32  input row feeding output row p via offset o; in_capacity = none
        in_idx     (L, P) int32        per listed offset, input rows (in_capacity on padding)
        out_idx    (L, P) int32        per listed offset, output rows, valid ones ascending
                                       (cap_out on padding)
        counts     (W,) int32          valid pairs per offset (all W offsets)
        out_coords (cap_out, 3) int32, out_mask (cap_out,) bool: the output sites
        overflow   () bool             output sites or pairs exceeded their capacity

    ``W`` is window^3. Pair lists are compacted: the ``counts[o]`` valid pairs first, valid
    output rows ascending (the "gather_scatter" dataflow visits only the chunks that hold them).
    ``submanifold`` means the output rows are the input rows. Then the centre offset is the
    identity (convolutions do it as a plain matmul; ``counts`` still counts its pairs) and
    offset W-1-o (displacement -d) holds exactly the pairs of offset o (displacement d) with in
    and out swapped, so only the L = W // 2 offsets before the centre are listed: row o of
    ``in_idx`` / ``out_idx`` is offset o, and offset W-1-o is (``out_idx[o]``, ``in_idx[o]``),
    whose output rows ascend only where the rows are in key order. :meth:`offset_lists` gives
    the lists of all W offsets. Other rulebooks list all L = W offsets. ``pair_capacity``
    only needs to hold the largest listed offset (the centre has no list).
    ``folded`` = B > 0 (stacked submanifold batches of B samples, the default build; 0: lists
    per sample): ``in_idx`` / ``out_idx`` hold, viewed as (L, B * P) (a reshape), one list per
    offset over the folded rows (sample b's row i is b * N + i; padding B * N) with the whole
    batch's valid pairs first; only its reshape to (B, L, P) has the batch axis, so its slices
    are not per-sample lists. Every other field is per sample as usual. ``rows`` (folded only,
    else None) (..., N) int32, viewed as (B * N,): the folded rows that are sites, ascending,
    then B * N: the centre's pair list (its pairs are (i, i)), so the conv does the centre for
    the sites only instead of a matmul over every row of the padded batch.
    """

    neighbors: jax.Array
    in_idx: jax.Array
    out_idx: jax.Array
    counts: jax.Array
    out_coords: jax.Array
    out_mask: jax.Array
    overflow: jax.Array
    window: int = dataclasses.field(metadata=dict(static=True))
    stride: int = dataclasses.field(metadata=dict(static=True))
    pad: int = dataclasses.field(metadata=dict(static=True))
    submanifold: bool = dataclasses.field(metadata=dict(static=True))
    in_capacity: int = dataclasses.field(metadata=dict(static=True))
    in_shape: tuple[int, int, int] = dataclasses.field(metadata=dict(static=True))
    out_shape: tuple[int, int, int] = dataclasses.field(metadata=dict(static=True))
    folded: int = dataclasses.field(default=0, metadata=dict(static=True))
    rows: jax.Array | None = None

    @property
    def out_capacity(self) -> int:
        return self.out_coords.shape[-2]

    @property
    def pair_capacity(self) -> int:
        return self.in_idx.shape[-1]

    @property
    def num_offsets(self) -> int:
        return self.window**3

    @property
    def num_pairs(self) -> jax.Array:
        """Total valid pairs, shape () (or (B,))."""
        return jnp.sum(self.counts, axis=-1)

    @property
    def num_lists(self) -> int:
        """Offsets with a pair list: W // 2 (submanifold: those before the centre) or W."""
        return self.in_idx.shape[-2]

    def offset_lists(self) -> tuple[jax.Array, jax.Array]:
        """(in, out) pair lists of all W offsets, (..., W, P) each (as ``in_idx`` / ``out_idx``,
        folded the same way): a submanifold rulebook's listed offsets, the centre's empty list
        (its pairs are the identity) and the swapped lists of the offsets after it. For
        reference and inspection; the convolutions read the listed offsets only."""
        if not self.submanifold:
            return self.in_idx, self.out_idx
        L, P = self.num_lists, self.pair_capacity
        batch = self.in_idx.shape[:-2]
        flat = self.in_idx.shape[:-2] if not self.folded else ()
        n_in = self.in_capacity * (self.folded or 1)  # padding of the (folded) rows
        ins = self.in_idx.reshape(*flat, L, -1)
        outs = self.out_idx.reshape(*flat, L, -1)
        empty = jnp.full(ins.shape[:-2] + (1, ins.shape[-1]), n_in, jnp.int32)
        full_in = jnp.concatenate([ins, empty, outs[..., ::-1, :]], axis=-2)
        full_out = jnp.concatenate([outs, empty, ins[..., ::-1, :]], axis=-2)
        return (full_in.reshape(*batch, 2 * L + 1, P), full_out.reshape(*batch, 2 * L + 1, P))

    def output_tensor(self, features, irreps, *, zero_padding: bool = True) -> SparseTensor:
        """A SparseTensor on this rulebook's output sites with the given features, zeroed on
        the rows that are not output sites (``zero_padding=False``: the caller guarantees they
        are zero already, as ``conv.apply_rulebook``'s outputs are; this saves a pass over the
        rows and a second buffer of them)."""
        if zero_padding:
            features = jnp.where(self.out_mask[..., None], features, 0)
        return SparseTensor(
            self.out_coords, features, self.out_mask, self.overflow, irreps, self.out_shape
        )

    def check(self) -> "Rulebook":
        """Raise CapacityOverflowError if the overflow flag is set (outside jit)."""
        raise_if_overflow(self.overflow, "Rulebook", force=True)
        return self


def window_offsets(window: int) -> np.ndarray:
    """Offsets d in {0..window-1}^3 (window^3, 3) int32, raster order (matches DHW kernels)."""
    r = np.arange(window)
    return np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3).astype(np.int32)


def _out_size(size: int, window: int, stride: int, pad: int) -> int:
    """Output grid size: the usual floor formula, extended by one (ceil mode) where the last
    input index would otherwise reach no output window, so that no active site is dropped."""
    out = (size + 2 * pad - window) // stride + 1
    if (out - 1) * stride - pad + window - 1 < size - 1:
        out += 1
    return max(out, 1)


def build_rulebook(
    coords,
    mask,
    spatial_shape,
    *,
    window: int,
    stride: int,
    pad: int,
    submanifold: bool,
    out_capacity: int | None = None,
    pair_capacity: int | None = None,
) -> Rulebook:
    """General rulebook for x_in = stride * x_out + d - pad (see module docstring).

    coords (N, 3) int32 and mask (N,) bool of the input sites; spatial_shape their grid.
    ``out_capacity`` (reach mode) defaults to N; ``pair_capacity`` per offset defaults to
    min(N, out_capacity), which can never overflow (each output row has at most one input per
    offset and vice versa). A smaller value compacts the pair lists (faster, may overflow).
    """
    in_shape = tuple(int(s) for s in spatial_shape)
    if int(np.prod(in_shape, dtype=np.int64)) >= EMPTY_KEY:
        raise ValueError(f"spatial_shape {in_shape} is too large for int32 keys")
    if submanifold and (stride != 1 or 2 * pad != window - 1):
        raise ValueError("submanifold rulebooks need stride 1 and a centred window")
    # submanifold outputs are the inputs: out_capacity is irrelevant (and must not recompile)
    out_capacity = None if submanifold else out_capacity
    static = (in_shape, int(window), int(stride), int(pad), bool(submanifold),
              None if out_capacity is None else int(out_capacity),
              None if pair_capacity is None else int(pair_capacity), _POLICY[-1],
              int(FOLD_MIN_ROWS))
    rb = _build(jnp.asarray(coords), jnp.asarray(mask), *static)
    raise_if_overflow(rb.overflow, "rulebook")
    return rb


@functools.partial(jax.jit, static_argnums=(2, 3, 4, 5, 6, 7, 8, 9, 10))
def _build(coords, mask, in_shape, window, stride, pad, submanifold, out_capacity, pair_capacity,
           policy, fold_min_rows):
    """The rulebook of one sample (coords (N, 3)) or of a stacked batch (leading axes)."""
    n_in = coords.shape[-2]
    batch = int(np.prod(coords.shape[:-2], dtype=np.int64))
    cells = int(np.prod(in_shape, dtype=np.int64))
    # a stacked batch folds (if its folded keys fit int32); one sample, or a batch of few rows
    # (the pose networks' levels: a few thousand), keeps the vectorised build, where the loop
    # over the valid rows would only add its fixed cost (measured ~5 % slower at 16 x 240 rows)
    if (policy == "folded" and submanifold and coords.ndim > 2 and batch * n_in >= fold_min_rows
            and batch * cells < EMPTY_KEY):
        pcap = n_in if pair_capacity is None else int(pair_capacity)
        return _build_folded(coords, mask, in_shape, window, pad, pcap)
    fast = policy == "folded"  # "vmapped": the build exactly as before (A/B)

    def per_sample(f):
        for _ in range(coords.ndim - 2):
            f = jax.vmap(f)
        return f

    out_cap = n_in if submanifold or out_capacity is None else int(out_capacity)
    pcap = min(n_in, out_cap) if pair_capacity is None else int(pair_capacity)
    sites = functools.partial(_sites, in_shape=in_shape, window=window, stride=stride, pad=pad,
                              submanifold=submanifold, out_cap=out_cap)
    neighbors, out_coords, out_mask, site_overflow = per_sample(sites)(coords, mask)
    out_shape = in_shape if submanifold else tuple(_out_size(s, window, stride, pad) for s in in_shape)
    n_w = window**3
    counts = jnp.sum(neighbors < n_in, axis=-2, dtype=jnp.int32)  # (..., W)
    compact = functools.partial(_compact_fast if fast else _compact, n_in=n_in, out_cap=out_cap,
                                pcap=pcap)
    if submanifold:  # only the offsets before the centre get lists (see Rulebook): the centre
        # is the identity (a matmul) and offset W-1-o holds o's pairs swapped
        in_idx, out_idx = per_sample(functools.partial(
            compact, offsets=tuple(range(n_w // 2))))(neighbors)
        listed = counts[..., : n_w // 2]
    else:
        in_idx, out_idx = per_sample(functools.partial(compact, offsets=tuple(range(n_w))))(neighbors)
        listed = counts
    overflow = site_overflow | jnp.any(listed > pcap, axis=-1)
    return Rulebook(
        neighbors, in_idx, out_idx, counts, out_coords, out_mask, overflow,
        window, stride, pad, submanifold, n_in, in_shape, out_shape,
    )


def _sites(coords, mask, *, in_shape, window, stride, pad, submanifold, out_cap):
    """One sample: (neighbour table (cap_out, W), output coords, output mask, output-site
    overflow)."""
    n_in = coords.shape[0]
    coords = coords.astype(jnp.int32)
    offsets = jnp.asarray(window_offsets(window))  # (W, 3)
    if submanifold:
        out_coords, out_mask = coords, mask
        site_overflow = jnp.asarray(False)
    else:
        out_shape = tuple(_out_size(s, window, stride, pad) for s in in_shape)
        # every output a window offset reaches from an active input: x_out = (x_in - d + pad) / s
        num = coords[None, :, :] - offsets[:, None, :] + pad  # (W, N, 3)
        exact = jnp.all(num % stride == 0, axis=-1)
        cand = num // stride
        ok = exact & in_grid(cand, out_shape) & mask[None, :]
        keys = encode_keys(cand, ok, out_shape).reshape(-1)
        uniq, n_out = unique_sorted_keys(keys, out_cap)
        site_overflow = n_out > out_cap
        out_mask = uniq != EMPTY_KEY
        out_coords = jnp.where(out_mask[:, None], decode_keys(uniq, out_shape),
                               jnp.asarray(out_shape, jnp.int32))
    # neighbour table: for every output row and offset, the input row (or n_in for none)
    in_keys = encode_keys(coords, mask, in_shape)
    if uses_dense_lookup(in_shape, n_in):
        neighbors = _lookup_dense(in_keys, out_coords, out_mask, in_shape, window, stride, pad)
    else:
        order = jnp.argsort(in_keys).astype(jnp.int32)
        sorted_keys = in_keys[order]
        neighbors = _lookup(sorted_keys, order, out_coords, out_mask, in_shape, window, stride, pad)
    return neighbors, out_coords, out_mask, site_overflow


def _append_pairs(buf, ins, rows, filled, none: int, cap: int):
    """Append the found pairs of a block of output rows to per-offset pair lists.

    ``buf`` (n_off * (cap + 1), 2) int32: offset o's list of (in, out) rows at o * (cap + 1),
    with a spare slot at its end that takes the pairs beyond ``cap`` (dropped; the caller flags
    the overflow); ``ins`` (n_off, R) input rows of output rows ``rows`` (R,) (``none``: no
    pair); ``filled`` (n_off,) pairs already listed. Counts with a matmul prefix count and
    writes one 2-wide 1-D scatter (XLA:CPU's cumsum and 2-index scatters are slow). Returns
    (buf, filled + pairs found)."""
    found = ins < none
    slot = filled[:, None] + prefix_count(found) - 1
    base = (jnp.arange(found.shape[0], dtype=jnp.int32) * (cap + 1))[:, None]
    idx = base + jnp.where(found & (slot < cap), slot, cap)
    pairs = jnp.stack([ins, jnp.broadcast_to(rows, found.shape)], axis=-1)
    buf = buf.at[idx.reshape(-1)].set(pairs.reshape(-1, 2), mode="promise_in_bounds")
    return buf, filled + jnp.sum(found, axis=1, dtype=jnp.int32)


def _compact_fast(neighbors, *, offsets, n_in, out_cap, pcap):
    """:func:`_compact` by :func:`_append_pairs` over all output rows at once (same lists;
    ~2x faster on XLA:CPU)."""
    sel = neighbors[:, jnp.asarray(offsets, jnp.int32)].T  # (n_off, cap_out)
    n_off = sel.shape[0]
    buf = jnp.broadcast_to(jnp.asarray([n_in, out_cap], jnp.int32), (n_off * (pcap + 1), 2))
    buf, _ = _append_pairs(buf, sel, jnp.arange(out_cap, dtype=jnp.int32),
                           jnp.zeros((n_off,), jnp.int32), n_in, pcap)
    buf = buf.reshape(n_off, pcap + 1, 2)[:, :pcap]
    return buf[..., 0], buf[..., 1]


def _build_folded(coords, mask, in_shape, window, pad, pcap):
    """Submanifold rulebook of one sample or a stacked batch, the batch folded (module
    docstring): coords (..., N, 3); per-offset lists of length B * pcap over the folded rows."""
    batch, n_in = coords.shape[:-2], coords.shape[-2]
    B = int(np.prod(batch, dtype=np.int64))
    N, cells, W = B * n_in, int(np.prod(in_shape, dtype=np.int64)), window**3
    c, P = W // 2, B * pcap
    coords = coords.astype(jnp.int32)
    flat_coords, flat_mask = coords.reshape(N, 3), mask.reshape(N)
    keys = encode_keys(coords, mask, in_shape)  # (..., N), EMPTY_KEY on padding
    sample = jnp.arange(N, dtype=jnp.int32) // n_in
    fkeys = jnp.where(flat_mask, keys.reshape(N) + sample * cells, EMPTY_KEY)
    # the valid rows ascending (padded with N to whole chunks): the loops visit only these
    R = max(1, min(ROW_CHUNK, N))
    n_pad = -(-N // R) * R
    pos = prefix_count(flat_mask) - 1
    n_valid = jnp.sum(flat_mask, dtype=jnp.int32)
    valid_rows = jnp.full((n_pad + 1,), N, jnp.int32).at[jnp.where(flat_mask, pos, n_pad)].set(
        jnp.arange(N, dtype=jnp.int32), mode="promise_in_bounds")[:n_pad]
    n_chunks = (n_valid + R - 1) // R
    # neighbour tables (vectorised: padding rows query nothing)
    offsets = jnp.asarray(window_offsets(window))
    X, Y, Z = in_shape
    dense = uses_dense_lookup(in_shape, n_in) and B * cells <= DENSE_LOOKUP_MAX_CELLS
    if dense:
        grid = jnp.full((B * cells,), N, jnp.int32).at[fkeys].set(
            jnp.arange(N, dtype=jnp.int32), mode="drop")
    else:
        order = jnp.argsort(fkeys).astype(jnp.int32)

    def lookup(offs):
        """(N, len(offs)) folded input rows (N: none) at these offsets; only what is read gets
        computed (the full table is the Rulebook's ``neighbors``, which the pair-list convs
        never read)."""
        if dense:
            q = flat_coords[:, None] + offsets[jnp.asarray(offs, jnp.int32)] - pad
            ok = in_grid(q, in_shape) & flat_mask[:, None]
            cell = sample[:, None] * cells + (q[..., 0] * Y + q[..., 1]) * Z + q[..., 2]
            return grid.at[jnp.where(ok, cell, B * cells)].get(mode="fill", fill_value=N)
        # the searches come in whole (dx, dy) columns: search all, keep these
        return _lookup(fkeys[order], order, flat_coords, flat_mask, in_shape, window, 1, pad,
                       key_base=sample * cells)[:, jnp.asarray(offs, jnp.int32)]

    full = lookup(tuple(range(W)))
    table = jnp.where(full < N, full - (sample * n_in)[:, None], n_in)  # per-sample rows
    half = lookup(tuple(range(c)))
    # d and -d hold the same pairs (in / out swapped), so counts[W-1-o] = counts[o]: half the
    # table counts them all (the centre, the identity, counts the valid rows)
    h = jnp.sum(half.reshape(B, n_in, c) < N, axis=1, dtype=jnp.int32)  # (B, c)
    n_rows = jnp.sum(mask.reshape(B, n_in), axis=1, dtype=jnp.int32)[:, None]
    counts = jnp.concatenate([h, n_rows, h[:, ::-1]], axis=1)  # (B, W)
    # the pair lists of the offsets before the centre (the rest are these swapped: Rulebook):
    # a loop over the valid rows only, compacting into one (c * (P + 1), 2) buffer of (in, out)
    # rows (:func:`_append_pairs`: one 2-wide scatter per chunk is cheaper on XLA:CPU than two
    # 1-D ones)
    def body(k, carry):
        buf, filled = carry
        rows = jax.lax.dynamic_slice(valid_rows, (k * R,), (R,))
        ins = half.at[rows].get(mode="fill", fill_value=N).T  # (c, R) folded rows
        return _append_pairs(buf, ins, rows, filled, N, P)

    init = (jnp.full((c * (P + 1), 2), N, jnp.int32), jnp.zeros((c,), jnp.int32))
    buf, _ = jax.lax.fori_loop(0, n_chunks, body, init)
    buf = buf.reshape(c, P + 1, 2)[:, :P]
    # (c, B * pcap) lists, reshaped to (..., c, pcap): see Rulebook.folded
    in_idx = buf[..., 0].reshape(*batch, c, pcap)
    out_idx = buf[..., 1].reshape(*batch, c, pcap)
    counts = counts.reshape(*batch, W)
    overflow = jnp.any(counts[..., :c] > pcap, axis=-1)
    return Rulebook(table.reshape(*batch, n_in, W), in_idx, out_idx, counts, coords, mask,
                    overflow, window, 1, pad, True, n_in, in_shape, in_shape,
                    folded=B if batch else 0,
                    rows=valid_rows[:N].reshape(*batch, n_in) if batch else None)


def _compact(neighbors, *, offsets, n_in, out_cap, pcap):
    """One sample: the pair lists (len(offsets), pcap) of these offsets, valid pairs first with
    output rows ascending (one cumsum and one scatter of (in, out) row pairs); pairs beyond pcap
    are dropped (the caller flags the overflow)."""
    sel = neighbors[:, jnp.asarray(offsets, jnp.int32)].T  # (n_off, cap_out)
    found_t = sel < n_in
    n_w = found_t.shape[0]
    rows = jnp.broadcast_to(jnp.arange(out_cap, dtype=jnp.int32), found_t.shape)
    slot = jnp.cumsum(found_t, axis=-1, dtype=jnp.int32) - 1
    slot = jnp.where(found_t & (slot < pcap), slot, pcap)  # pcap = dropped (a spare slot)
    w_idx = jnp.broadcast_to(jnp.arange(n_w, dtype=jnp.int32)[:, None], found_t.shape)
    pairs = jnp.stack([sel, rows], axis=-1)  # (n_off, cap_out, 2)
    buf = jnp.broadcast_to(jnp.asarray([n_in, out_cap], jnp.int32), (n_w, pcap + 1, 2))
    buf = buf.at[w_idx, slot].set(pairs, mode="promise_in_bounds")  # slot is in [0, pcap]
    return buf[:, :pcap, 0], buf[:, :pcap, 1]


def uses_dense_lookup(in_shape, n_in: int) -> bool:
    """Whether rulebooks on a grid ``in_shape`` with ``n_in`` input rows (per sample) find
    neighbours in a dense grid of row indices rather than by sorted-key searches (same result)."""
    cells = int(np.prod(in_shape, dtype=np.int64))
    return cells <= DENSE_LOOKUP_MAX_CELLS and cells <= DENSE_LOOKUP_CELLS_PER_ROW * max(n_in, 1)


def dense_row_lookup(keys, coords, shape, none: int, valid=None):
    """Row of each query coordinate ``coords`` (..., 3) int32 among the rows whose coordinate
    keys are ``keys`` (n,) int32, through a dense (X * Y * Z,) grid of row indices (the lookup
    :func:`uses_dense_lookup` selects); ``none`` where no row sits there, the query lies
    outside ``shape`` or ``valid`` (..., bool, optional) is False. Padding rows carry EMPTY_KEY
    (past the grid: dropped by the scatter)."""
    X, Y, Z = shape
    cells = X * Y * Z
    grid = jnp.full((cells,), none, jnp.int32)
    grid = grid.at[keys].set(jnp.arange(keys.shape[0], dtype=jnp.int32), mode="drop")
    ok = in_grid(coords, shape) if valid is None else valid & in_grid(coords, shape)
    q = jnp.where(ok, (coords[..., 0] * Y + coords[..., 1]) * Z + coords[..., 2], cells)
    return grid.at[q].get(mode="fill", fill_value=none)


def _lookup_dense(in_keys, out_coords, out_mask, in_shape, window, stride, pad):
    """The neighbour table of :func:`_lookup` by :func:`dense_row_lookup`: queries outside the
    grid or from padding output rows give n_in ("none")."""
    q = stride * out_coords[:, None, :] + jnp.asarray(window_offsets(window))[None] - pad
    return dense_row_lookup(in_keys, q, in_shape, in_keys.shape[0], out_mask[:, None])


def _lookup(sorted_keys, order, out_coords, out_mask, in_shape, window, stride, pad,
            key_base=None):
    """Neighbour table (cap_out, window^3): input row of x_in = stride * x_out + d - pad, or n_in.

    The window offsets sharing (dx, dy) query ``window`` consecutive keys k0, k0 + 1, ... (z is
    the fastest axis of the key), so one binary search per (dx, dy) column finds the insertion
    point of k0 and the following keys are checked by walking forward (active keys are unique):
    window^2 searches per output row instead of window^3. ``key_base`` (cap_out,) is added to
    each row's keys (a folded batch: b * cells).
    """
    n_in = sorted_keys.shape[0]
    X, Y, Z = in_shape
    base = jnp.asarray(window_offsets(window)[::window])  # (window^2, 3), dz = 0
    q = stride * out_coords[:, None, :] + base[None, :, :] - pad  # (cap_out, window^2, 3)
    col_ok = out_mask[:, None] & (q[..., 0] >= 0) & (q[..., 0] < X) & (q[..., 1] >= 0) & (q[..., 1] < Y)
    z0 = q[..., 2]
    run_ok = col_ok & (z0 < Z) & (z0 + window > 0)
    # invalid runs query negative keys that match nothing (active keys are >= 0)
    k = (q[..., 0] * Y + q[..., 1]) * Z + z0
    k = k if key_base is None else k + key_base[:, None]
    k0 = jnp.where(run_ok, k, -window - 1).astype(jnp.int32)
    pos = jnp.searchsorted(sorted_keys, k0).astype(jnp.int32)  # insertion point of k0
    cols = []
    for dz in range(window):
        p = jnp.minimum(pos, n_in - 1)
        hit = sorted_keys[p] == k0 + dz
        z = z0 + dz
        ok = col_ok & (z >= 0) & (z < Z) & hit
        cols.append(jnp.where(ok, order[p], n_in))
        pos = pos + hit  # now the insertion point of k0 + dz + 1
    return jnp.stack(cols, axis=-1).reshape(out_coords.shape[0], -1).astype(jnp.int32)


def tight_pair_capacity(rulebook: Rulebook, margin: float = 1.0, multiple: int = 256) -> int:
    """A per-offset ``pair_capacity`` that fits this (concrete) rulebook's pair lists.

    The largest list (over offsets, and over samples of a stacked batch) times ``margin``,
    rounded up to ``multiple``. Pair lists are padded to the capacity, so the default (the row
    capacity) does up to ~2x the needed work on surface data; size with this on a few
    representative inputs (with a margin) and pass it to ``conv_rulebook`` in the training loop.
    A too small value is never silent: it sets the overflow flag.
    """
    counts = np.asarray(rulebook.counts)
    if rulebook.submanifold:  # the centre has no pair list
        counts = np.delete(counts, rulebook.num_offsets // 2, axis=-1)
    need = int(np.ceil(int(counts.max(initial=0)) * float(margin)))
    return max(multiple, -(-need // multiple) * multiple)


def conv_rulebook(
    st: SparseTensor,
    kernel_size: int = 3,
    mode: str = "submanifold",
    out_capacity: int | None = None,
    pair_capacity: int | None = None,
) -> Rulebook:
    """Rulebook of a stride-1 convolution with an s^3 kernel ("submanifold" or "dilating").

    Dilating output sites are all sites within the kernel's reach of an active input,
    deduplicated into ``out_capacity`` rows (default: the input capacity).
    """
    if mode not in ("submanifold", "dilating"):
        raise ValueError(f"mode must be 'submanifold' or 'dilating', got {mode!r}")
    if kernel_size % 2 != 1:
        raise ValueError(f"kernel_size must be odd, got {kernel_size}")
    return build_rulebook(
        st.coords, st.mask, st.spatial_shape, window=kernel_size, stride=1,
        pad=(kernel_size - 1) // 2, submanifold=mode == "submanifold",
        out_capacity=out_capacity, pair_capacity=pair_capacity,
    )


def pool_rulebook(
    st: SparseTensor,
    window: int = 2,
    stride: int = 2,
    pad: int = 0,
    out_capacity: int | None = None,
) -> Rulebook:
    """Rulebook of a pooling window (default 2^3, stride 2).

    The output grid has the usual floor size, one larger where an odd size would otherwise
    leave the last input row unpooled (no site is ever dropped). The 2^3 / stride 2 window
    keeps exact equivariance under the 24 grid rotations when the grid size is even (odd
    sizes break the symmetry of the blocks); the original's 3^3 / stride 2 / pad 1 window is
    available with window=3, pad=1.
    """
    return build_rulebook(
        st.coords, st.mask, st.spatial_shape, window=window, stride=stride, pad=pad,
        submanifold=False, out_capacity=out_capacity,
    )
