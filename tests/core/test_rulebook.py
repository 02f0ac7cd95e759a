"""Rulebooks checked against brute force: every (output, input, offset) pair, and pooling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import FULL, dense_conv, random_sparse

import ssconv_jax as sj
from ssconv_jax.core.rulebook import window_offsets


def _brute_pairs(out_coords, out_mask, in_coords, in_mask, window, stride, pad):
    """{(out row, offset index) -> in row} by direct search."""
    offsets = window_offsets(window)
    where = {tuple(c): i for i, c in enumerate(np.asarray(in_coords)) if in_mask[i]}
    pairs = {}
    for p, c in enumerate(np.asarray(out_coords)):
        if not out_mask[p]:
            continue
        for o, d in enumerate(offsets):
            q = where.get(tuple(stride * c + d - pad))
            if q is not None:
                pairs[(p, o)] = q
    return pairs


def _rulebook_pairs(rb):
    table = {}
    nb = np.asarray(rb.neighbors)
    for p, o in zip(*np.nonzero(nb < rb.in_capacity), strict=True):
        table[(int(p), int(o))] = int(nb[p, o])
    lists = {}
    all_in, all_out = rb.offset_lists()
    assert all_in.shape[0] == rb.num_offsets
    assert rb.num_lists == (rb.num_offsets // 2 if rb.submanifold else rb.num_offsets)
    for o in range(rb.num_offsets):
        ins, outs = np.asarray(all_in[o]), np.asarray(all_out[o])
        valid = outs < rb.out_capacity
        if o < rb.num_lists:  # listed offsets: valid output rows ascend
            assert np.all(np.diff(outs[valid]) > 0), "output rows must be ascending per offset"
            np.testing.assert_array_equal(ins, rb.in_idx[o])
        else:  # the mirrors of a submanifold rulebook: each output row at most once
            assert len(set(outs[valid].tolist())) == int(valid.sum())
        assert np.all(ins[~valid] == rb.in_capacity)
        for q, p in zip(ins[valid], outs[valid], strict=True):
            lists[(int(p), o)] = int(q)
    return table, lists


@pytest.mark.parametrize("mode,window,stride,pad", [
    ("submanifold", 3, 1, 1), ("submanifold", 5, 1, 2), ("dilating", 3, 1, 1),
    ("pool", 2, 2, 0), ("pool", 3, 2, 1),
])
def test_rulebook_equals_brute_force(mode, window, stride, pad):
    st, _ = random_sparse("1x0e", density=0.25, seed=window + stride)
    if mode == "pool":
        rb = sj.pool_rulebook(st, window, stride, pad)
    else:
        rb = sj.conv_rulebook(st, window, mode, FULL)
    m_in, m_out = np.asarray(st.mask), np.asarray(rb.out_mask)
    ref = _brute_pairs(rb.out_coords, m_out, st.coords, m_in, window, stride, pad)
    table, lists = _rulebook_pairs(rb)
    assert table == ref
    if rb.submanifold:  # the identity centre has no pair list but is counted
        centre = rb.num_offsets // 2
        assert all(o != centre for _, o in lists)
        ref = {k: v for k, v in ref.items() if k[1] != centre}
    assert lists == ref
    assert int(rb.num_pairs) == len(table)
    assert not bool(rb.overflow)
    # every active input reaches an output (nothing dropped)
    assert {q for q in table.values()} == set(np.nonzero(m_in)[0].tolist())


def test_tight_pair_capacity_for_submanifold():
    st, x = random_sparse("2x0e", density=0.25, seed=11)
    rb = sj.conv_rulebook(st)
    centre = 13
    largest = int(np.max(np.delete(np.asarray(rb.counts), centre)))
    assert largest < int(st.num_active)  # the centre (identity) is the largest list
    assert sj.tight_pair_capacity(rb, multiple=1) == largest
    assert sj.tight_pair_capacity(rb, margin=1.5, multiple=8) % 8 == 0
    tight = sj.conv_rulebook(st, pair_capacity=largest)
    assert tight.pair_capacity == largest and not bool(tight.overflow)
    K = np.random.default_rng(0).normal(size=(3, 3, 3, 2, 2)).astype(np.float32)
    ref = dense_conv(x, K) * (np.abs(x).sum(-1, keepdims=True) > 0)
    for df in sj.DATAFLOWS:
        y = sj.sparse_conv(st, K, rulebook=tight, dataflow=df)
        np.testing.assert_allclose(y.to_dense(), ref, atol=2e-5)
    with pytest.raises(sj.CapacityOverflowError):
        sj.conv_rulebook(st, pair_capacity=largest - 1)


def test_stacked_rulebook_equals_per_sample():
    sts = [random_sparse("1x0e", seed=s)[0] for s in (1, 2)]
    batch = jax.tree.map(lambda *a: jnp.stack(a), *sts)
    rb = sj.conv_rulebook(batch, 3, "dilating", FULL)
    for i, s in enumerate(sts):
        one = sj.conv_rulebook(s, 3, "dilating", FULL)
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(rb), strict=True):
            np.testing.assert_array_equal(a, b[i])


def test_pool_3x3_stride2_matches_dense_and_large_grid_keys():
    st, x = random_sparse("2x0e", seed=4)
    y = sj.avg_pool(st, window=3, stride=2, rulebook=sj.pool_rulebook(st, 3, 2, 1))
    ref = jax.lax.reduce_window(x, 0.0, jax.lax.add, (3, 3, 3, 1), (2, 2, 2, 1),
                                ((1, 1), (1, 1), (1, 1), (0, 0))) / 27
    np.testing.assert_allclose(y.to_dense(), ref, atol=1e-6)
    # a 1000^3 grid still fits int32 keys; neighbours are found across the whole range
    coords = np.array([[0, 0, 0], [999, 999, 998], [999, 999, 999], [500, 0, 999]])
    big = sj.SparseTensor.from_coords(coords, np.ones((4, 1), np.float32), (1000,) * 3)
    rb = sj.conv_rulebook(big)
    assert int(rb.num_pairs) == 4 + 2
    with pytest.raises(ValueError, match="too large"):
        sj.conv_rulebook(sj.SparseTensor.from_coords(coords, np.ones((4, 1), np.float32), (2000,) * 3))



def test_rows_out_of_key_order_and_the_searched_lookup(monkeypatch):
    """Submanifold rulebooks list the offsets before the centre, whose swapped lists are those
    of the offsets after it, in and out of key order. The dense-grid lookup and the sorted-key
    search give the same table. Both checked against brute force."""
    from ssconv_jax.core import rulebook as R

    st, _ = random_sparse("1x0e", density=0.25, seed=5)
    n = int(st.num_active)
    perm = np.random.default_rng(0).permutation(n)
    coords = np.asarray(st.coords)[:n][perm]
    shuffled = sj.SparseTensor.from_coords(coords, np.asarray(st.features)[:n][perm],
                                           st.spatial_shape, capacity=st.capacity)
    for s in (st, shuffled):
        rb = sj.conv_rulebook(s)
        ref = _brute_pairs(s.coords, np.asarray(s.mask), s.coords, np.asarray(s.mask), 3, 1, 1)
        table, lists = _rulebook_pairs(rb)  # also checks valid output rows ascend per list
        assert table == ref
        assert lists == {k: v for k, v in ref.items() if k[1] != 13}
    kw = dict(in_shape=shuffled.spatial_shape, window=3, stride=1, pad=1, submanifold=True,
              out_cap=shuffled.capacity)
    assert R.uses_dense_lookup(shuffled.spatial_shape, shuffled.capacity)
    dense = R._sites(shuffled.coords, shuffled.mask, **kw)[0]
    monkeypatch.setattr(R, "DENSE_LOOKUP_MAX_CELLS", 0)
    assert not R.uses_dense_lookup(shuffled.spatial_shape, shuffled.capacity)
    np.testing.assert_array_equal(R._sites(shuffled.coords, shuffled.mask, **kw)[0], dense)


def test_prefix_count_equals_cumsum():
    """The matmul running count of the compactions is the integer cumsum, at lengths around its
    block size and across the recursion (n > 128^2)."""
    from ssconv_jax.core.keys import prefix_count

    r = np.random.default_rng(0)
    for shape in [(3, 129), (2, 20000)]:
        flags = r.random(shape) < 0.6
        np.testing.assert_array_equal(prefix_count(jnp.asarray(flags)), np.cumsum(flags, -1))


def _stacked_pair(shuffle: bool):
    """Two samples of different fill in one stacked batch; the first with rows out of key order
    if ``shuffle``."""
    sts = [random_sparse("1x0e", density=d, seed=s)[0] for s, d in ((5, 0.25), (6, 0.1))]
    if shuffle:
        st = sts[0]
        n = int(st.num_active)
        perm = np.random.default_rng(0).permutation(n)
        sts[0] = sj.SparseTensor.from_coords(np.asarray(st.coords)[:n][perm],
                                             np.asarray(st.features)[:n][perm],
                                             st.spatial_shape, capacity=st.capacity)
    return sts, jax.tree.map(lambda *a: jnp.stack(a), *sts)


@pytest.mark.parametrize("shuffle,dense", [(False, True), (True, False)])
def test_folded_stacked_rulebook_equals_vmapped_build(shuffle, dense, monkeypatch):
    """The default build of a stacked submanifold batch folds it: every per-sample field equals
    the vmapped (previous) build's, and each offset's one list over the folded rows is exactly
    the vmapped build's per-sample lists merged (pair_conv.merge_batch), padding included (both
    list the offsets before the centre only); with rows in and out of key order, by the
    dense-grid lookup and by the sorted-key search."""
    from ssconv_jax.core import rulebook as R
    from ssconv_jax.core.pair_conv import merge_batch

    sts, batch = _stacked_pair(shuffle)
    assert sj.conv_rulebook(batch).folded == 0  # a batch of few rows keeps the vectorised build
    monkeypatch.setattr(R, "FOLD_MIN_ROWS", 0)
    if not dense:
        monkeypatch.setattr(R, "DENSE_LOOKUP_MAX_CELLS", 0)
    rb = sj.conv_rulebook(batch)
    with R.build_policy("vmapped"):
        old = sj.conv_rulebook(batch)
    assert rb.folded == 2 and old.folded == 0
    for field in ("neighbors", "counts", "out_coords", "out_mask", "overflow"):
        np.testing.assert_array_equal(getattr(rb, field), getattr(old, field), err_msg=field)
    n, L, P = rb.in_capacity, rb.num_lists, rb.pair_capacity
    # the centre's list: the folded rows that are sites, ascending, then padding 2 n
    sites = np.flatnonzero(np.asarray(batch.mask).reshape(-1))
    assert rb.rows.shape == (2, n) and old.rows is None
    np.testing.assert_array_equal(rb.rows.reshape(-1), np.r_[sites, np.full(2 * n - len(sites), 2 * n)])
    assert L == old.num_lists == rb.num_offsets // 2
    ins, outs, _ = merge_batch(old.in_idx, old.out_idx, old.counts, n, n)
    np.testing.assert_array_equal(rb.in_idx.reshape(L, 2 * P), ins)
    np.testing.assert_array_equal(rb.out_idx.reshape(L, 2 * P), outs)
    # the lists of all offsets, folded: the centre's empty, the mirrors swapped
    full_in, full_out = (a.reshape(2 * L + 1, 2 * P) for a in rb.offset_lists())
    assert np.all(np.asarray(full_in[L]) == 2 * n) and np.all(np.asarray(full_out[L]) == 2 * n)
    np.testing.assert_array_equal(full_in[L + 1:], outs[::-1])
    np.testing.assert_array_equal(full_out[L + 1:], ins[::-1])
    for i, s in enumerate(sts):  # and the pairs are the brute-force ones
        ref = _brute_pairs(s.coords, np.asarray(s.mask), s.coords, np.asarray(s.mask), 3, 1, 1)
        nb = np.asarray(rb.neighbors[i])
        table = {(int(p), int(o)): int(nb[p, o]) for p, o in np.argwhere(nb < n)}
        assert table == ref
    with pytest.raises(ValueError, match="policy"):
        with R.build_policy("nope"):
            pass


def test_folded_pair_capacity_and_overflow(monkeypatch):
    """A per-sample pair_capacity keeps its meaning in the folded build: the lists hold
    B * pair_capacity, and a sample whose list exceeds it is flagged (an error outside jit)."""
    from ssconv_jax.core import rulebook as R

    monkeypatch.setattr(R, "FOLD_MIN_ROWS", 0)
    _, batch = _stacked_pair(False)
    largest = sj.tight_pair_capacity(sj.conv_rulebook(batch), multiple=1)
    rb = sj.conv_rulebook(batch, pair_capacity=largest)
    assert rb.folded == 2 and rb.in_idx.shape == (2, 13, largest)
    assert not bool(np.any(rb.overflow))
    with pytest.raises(sj.CapacityOverflowError):
        sj.conv_rulebook(batch, pair_capacity=largest - 1)
    # under jit the flag travels instead, and the counts stay the true ones (pairs dropped from
    # the lists included), so tight_pair_capacity still says what would have fitted
    small = jax.jit(lambda b: sj.conv_rulebook(b, pair_capacity=largest - 1))(batch)
    assert bool(np.any(small.overflow))
    np.testing.assert_array_equal(small.counts, rb.counts)
    assert sj.tight_pair_capacity(small, multiple=1) == largest
