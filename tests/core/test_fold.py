"""Folding a stacked batch into one SparseTensor (core/fold.py): the folded tensor against the
samples it came from, convolutions through it against each sample's own and the dense lax conv,
gradients, capacity (measured, given, overflowing) and bad arguments."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ssconv_jax as sj
from tests.helpers import dense_conv, random_sparse


def _batch():
    """Three samples of unequal size (one with its rows out of key order), stacked."""
    sts, xs = zip(*[random_sparse("2x0e+1x1o", density=d, seed=s)
                    for s, d in ((1, 0.25), (2, 0.05), (3, 0.15))], strict=True)
    sts = list(sts)
    s = sts[2]
    n = int(s.num_active)
    perm = np.random.default_rng(0).permutation(n)
    sts[2] = sj.SparseTensor.from_coords(np.asarray(s.coords)[:n][perm],
                                         np.asarray(s.features)[:n][perm], s.spatial_shape,
                                         s.irreps, capacity=s.capacity)
    return sts, xs, jax.tree.map(lambda *a: jnp.stack(a), *sts)


def test_folded_tensor_holds_every_sample_shifted_along_x():
    sts, _, batch = _batch()
    folded, fold = sj.fold_batch(batch)
    S = 8  # X + gap = 7, rounded up to a multiple of align = 8
    assert folded.spatial_shape == (3 * S,) + batch.spatial_shape[1:]
    active = int(np.sum(batch.mask))
    assert folded.capacity == 256 and int(folded.num_active) == active
    c, f, m = (np.asarray(a) for a in (folded.coords, folded.features, folded.mask))
    assert np.all(m[:active]) and not np.any(m[active:])
    assert np.all(c[~m] == np.asarray(folded.spatial_shape)) and np.all(f[~m] == 0)
    start = 0
    for b, s in enumerate(sts):  # sample b's rows, in its own order, at x + b * S
        n = int(s.num_active)
        want = np.asarray(s.coords)[:n] + np.array([b * S, 0, 0])
        np.testing.assert_array_equal(c[start:start + n], want)
        np.testing.assert_array_equal(f[start:start + n], np.asarray(s.features)[:n])
        start += n
    assert not bool(folded.overflow)
    back = fold.unfold(folded)  # unfolding the folded input gives the batch back
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(batch), strict=True):
        np.testing.assert_array_equal(a, b)


def test_convolution_through_the_fold_equals_each_sample_and_dense():
    sts, xs, batch = _batch()
    K = np.random.default_rng(4).normal(size=(3, 3, 3, 5, 5)).astype(np.float32)

    @jax.jit
    def through_fold(b, k):  # under jit the capacity is given
        folded, fold = sj.fold_batch(b, capacity=128)
        return fold.unfold(sj.sparse_conv(folded, k, irreps_out=b.irreps))

    y = through_fold(batch, K)
    assert y.irreps == batch.irreps and y.features.shape == batch.features.shape
    for i, (s, x) in enumerate(zip(sts, xs, strict=True)):
        own = sj.sparse_conv(s, K).features
        np.testing.assert_allclose(y.features[i], own, atol=1e-5)
        if i < 2:  # the rows of the unshuffled samples are the dense grid's order
            ref = dense_conv(x, K) * (np.abs(x).sum(-1, keepdims=True) > 0)
            np.testing.assert_allclose(sj.SparseTensor.to_dense(y)[i], ref, atol=2e-5)
    assert np.all(np.asarray(y.features)[~np.asarray(batch.mask)] == 0)

    def loss(f, k, fold):
        b = batch.replace(features=f)
        if fold:
            folded, bf = sj.fold_batch(b, capacity=128)
            out = bf.unfold(sj.sparse_conv(folded, k, irreps_out=b.irreps)).features
        else:
            out = sj.sparse_conv(b, k).features
        return jnp.sum(jnp.sin(out) * jnp.arange(out.shape[-1]))

    got = jax.grad(loss, argnums=(0, 1))(batch.features, K, True)
    want = jax.grad(loss, argnums=(0, 1))(batch.features, K, False)
    for a, b in zip(got, want, strict=True):
        assert float(jnp.max(jnp.abs(b))) > 0.1  # a gradient that can be wrong
        np.testing.assert_allclose(a, b, atol=1e-4)


def test_pooling_lines_up_with_each_sample_and_align_sets_the_spacing():
    sts, _, batch = _batch()
    assert sj.fold_batch(batch, gap=2, align=1)[0].spatial_shape[0] == 3 * 8
    assert sj.fold_batch(batch, gap=1, align=1)[0].spatial_shape[0] == 3 * 7
    folded, _ = sj.fold_batch(batch)  # spacing 8: two stride-2 poolings line up
    pooled = sj.avg_pool(sj.avg_pool(folded, out_capacity=128), out_capacity=64)
    dense = np.asarray(pooled.to_dense())  # (3 * 2, 2, 2, C): sample b at x = 2b .. 2b + 1
    for b, s in enumerate(sts):
        own = np.asarray(sj.avg_pool(sj.avg_pool(s, out_capacity=64), out_capacity=64).to_dense())
        np.testing.assert_allclose(dense[2 * b: 2 * b + 2], own, atol=1e-6)
    odd, _ = sj.fold_batch(batch, align=1)  # spacing 7: sample 1's blocks are shifted
    shifted = np.asarray(sj.avg_pool(odd, out_capacity=128).to_dense())
    own = np.asarray(sj.avg_pool(sts[1], out_capacity=64).to_dense())
    assert not np.allclose(shifted[3:6], own, atol=1e-6)  # the check can fail


def test_capacity_overflow_and_bad_arguments():
    _, _, batch = _batch()
    active = int(np.sum(batch.mask))
    with pytest.raises(sj.CapacityOverflowError, match="fold_batch"):
        sj.fold_batch(batch, capacity=active - 1)
    folded, _ = jax.jit(lambda b: sj.fold_batch(b, capacity=active - 1))(batch)
    assert bool(folded.overflow) and int(folded.num_active) == active - 1  # flagged, not silent
    with pytest.raises(ValueError, match="capacity: needed under jit"):
        jax.jit(lambda b: sj.fold_batch(b)[0].features)(batch)
    with pytest.raises(ValueError, match="capacity: must be a positive int"):
        sj.fold_batch(batch, capacity=0)
    with pytest.raises(ValueError, match="gap"):
        sj.fold_batch(batch, gap=0)
    with pytest.raises(ValueError, match="align"):
        sj.fold_batch(batch, align=0)
    with pytest.raises(ValueError, match="stacked batch"):
        sj.fold_batch(jax.tree.map(lambda a: a[0], batch))
    folded, fold = sj.fold_batch(batch)
    dilated = sj.sparse_conv(folded, np.ones((3, 3, 3, 5, 5), np.float32), mode="dilating",
                             out_capacity=1024)
    with pytest.raises(ValueError, match="folded sites"):
        fold.unfold(dilated)
