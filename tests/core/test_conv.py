import e3nn_jax as e3nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import CAPACITY, FULL, dense_conv, random_sparse

import ssconv_jax as sj
from ssconv_jax.core.conv import DEFAULT_DATAFLOW

IRREPS_IN = "2x0e+1x1o+1x2e"  # dim 10
IRREPS_OUT = "1x0e+1x1o+1x3o"  # dim 11


def _active(x):
    return (np.abs(x).sum(-1) > 0)[..., None]


def _reach(x, s):
    """Sites within the kernel's reach of an active input (dense reference)."""
    a = _active(x)[..., 0].astype(np.float32)[None, ..., None]
    ones = jnp.ones((s, s, s, 1, 1))
    return np.asarray(dense_conv(a[0], ones) > 0)


@pytest.mark.parametrize("kernel_size", [3, 5])
@pytest.mark.parametrize("dataflow", sj.DATAFLOWS)
def test_matches_dense_lax_conv_any_kernel(kernel_size, dataflow):
    st, x = random_sparse("3x0e", seed=kernel_size)
    rng = np.random.default_rng(1)
    K = rng.normal(size=(kernel_size,) * 3 + (3, 4)).astype(np.float32)
    ref = np.asarray(dense_conv(x, K))
    sub = sj.sparse_conv(st, K, "submanifold", dataflow=dataflow)
    np.testing.assert_allclose(sub.to_dense(), ref * _active(x), atol=2e-5)
    dil = sj.sparse_conv(st, K, "dilating", FULL, dataflow=dataflow)
    reach = _reach(x, kernel_size)
    assert int(dil.num_active) == int(reach.sum())
    np.testing.assert_allclose(dil.to_dense(), ref * reach, atol=2e-5)


@pytest.mark.parametrize("mode", ["submanifold", "dilating"])
def test_steerable_kernel_irreps_mixture_matches_dense(mode):
    st, x = random_sparse(IRREPS_IN)
    n = sj.num_basis(IRREPS_IN, IRREPS_OUT)
    K = sj.steerable_kernel(jax.random.normal(jax.random.PRNGKey(0), (n,)), IRREPS_IN, IRREPS_OUT)
    y = sj.sparse_conv(st, K, mode, FULL, irreps_out=IRREPS_OUT)
    assert y.irreps == e3nn.Irreps(IRREPS_OUT)
    ref = np.asarray(dense_conv(x, K))
    mask = _active(x) if mode == "submanifold" else _reach(x, 3)
    np.testing.assert_allclose(y.to_dense(), ref * mask, atol=2e-5)


def test_gradients_match_dense():
    st, x = random_sparse(IRREPS_IN, seed=3)
    n = sj.num_basis(IRREPS_IN, IRREPS_OUT)
    w = jax.random.normal(jax.random.PRNGKey(1), (n,))
    act = jnp.asarray(_active(x), jnp.float32)
    probe = jax.random.normal(jax.random.PRNGKey(2), (6, 6, 6, e3nn.Irreps(IRREPS_OUT).dim))

    def sparse_loss(w, feats):
        K = sj.steerable_kernel(w, IRREPS_IN, IRREPS_OUT)
        y = sj.sparse_conv(st.with_features(feats), K, irreps_out=IRREPS_OUT)
        return jnp.sum(y.to_dense() * probe)

    def dense_loss(w, xd):
        K = sj.steerable_kernel(w, IRREPS_IN, IRREPS_OUT)
        return jnp.sum(dense_conv(xd * act, K) * act * probe)

    gw, gf = jax.grad(sparse_loss, (0, 1))(w, st.features)
    rw, rx = jax.grad(dense_loss, (0, 1))(w, jnp.asarray(x))
    np.testing.assert_allclose(gw, rw, rtol=1e-4, atol=1e-4)
    c = np.asarray(st.coords[st.mask])
    np.testing.assert_allclose(gf[np.asarray(st.mask)], rx[c[:, 0], c[:, 1], c[:, 2]], atol=1e-4)
    assert np.all(np.asarray(gf[~np.asarray(st.mask)]) == 0)  # no gradient into padding


def test_padding_is_inert():
    st, x = random_sparse("2x0e", seed=5, capacity=48)
    big = sj.SparseTensor.from_dense(x, CAPACITY, "2x0e")
    K = np.random.default_rng(0).normal(size=(3, 3, 3, 2, 3)).astype(np.float32)
    for mode in ("submanifold", "dilating"):
        a = sj.sparse_conv(st, K, mode, FULL)
        b = sj.sparse_conv(big, K, mode, FULL)
        np.testing.assert_allclose(a.to_dense(), b.to_dense(), atol=1e-6)
        assert np.all(np.asarray(b.features[~np.asarray(b.mask)]) == 0)


def test_vmap_equals_loop_and_batched_input():
    sts = [random_sparse("2x0e", seed=s)[0] for s in range(3)]
    batch = jax.tree.map(lambda *a: jnp.stack(a), *sts)
    K = np.random.default_rng(0).normal(size=(3, 3, 3, 2, 2)).astype(np.float32)
    f = jax.jit(jax.vmap(lambda s: sj.sparse_conv(s, K, "dilating", FULL).to_dense()))
    out = f(batch)
    direct = sj.sparse_conv(batch, K, "dilating", FULL).to_dense()  # batched SparseTensor directly
    for i, s in enumerate(sts):
        ref = sj.sparse_conv(s, K, "dilating", FULL).to_dense()
        np.testing.assert_allclose(out[i], ref, atol=1e-6)
        np.testing.assert_allclose(direct[i], ref, atol=1e-6)


def test_rulebook_reuse_and_overflow_errors():
    st, x = random_sparse("1x0e", density=0.3, seed=7)
    K = np.ones((3, 3, 3, 1, 1), np.float32)
    rb = sj.conv_rulebook(st)
    a = sj.sparse_conv(st, K, rulebook=rb)
    np.testing.assert_allclose(a.features, sj.sparse_conv(st, K).features)
    # pairs = for each active site, the active sites in its 3^3 window (a dense count)
    counts = np.asarray(dense_conv(_active(x).astype(np.float32), K))[_active(x)[..., 0]]
    assert int(rb.num_pairs) == int(counts.sum())
    with pytest.raises(sj.CapacityOverflowError):
        sj.sparse_conv(st, K, "dilating", out_capacity=int(st.num_active))
    with pytest.raises(sj.CapacityOverflowError):
        sj.conv_rulebook(st, pair_capacity=2)
    # under jit the same overflow surfaces as a flag, raised by .check()
    y = jax.jit(lambda s: sj.sparse_conv(s, K, "dilating", out_capacity=10))(st)
    with pytest.raises(sj.CapacityOverflowError):
        y.check()


def test_bad_arguments():
    st, _ = random_sparse("2x0e")
    with pytest.raises(ValueError, match="input channels"):
        sj.sparse_conv(st, np.ones((3, 3, 3, 3, 1), np.float32))
    with pytest.raises(ValueError, match="kernel must have shape"):
        sj.sparse_conv(st, np.ones((3, 3, 2, 1), np.float32))
    with pytest.raises(ValueError, match="irreps_out"):
        sj.sparse_conv(st, np.ones((3, 3, 3, 2, 2), np.float32), irreps_out="1x1o")
    with pytest.raises(ValueError, match="mode"):
        sj.sparse_conv(st, np.ones((3, 3, 3, 2, 2), np.float32), mode="full")
    with pytest.raises(ValueError, match="dataflow"):
        sj.sparse_conv(st, np.ones((3, 3, 3, 2, 2), np.float32), dataflow="magic")


@pytest.mark.parametrize("dataflows", [
    (DEFAULT_DATAFLOW,),
    pytest.param(tuple(d for d in sj.DATAFLOWS if d != DEFAULT_DATAFLOW), marks=pytest.mark.slow)])
def test_folded_stacked_batch_equals_each_sample_and_dense(monkeypatch, dataflows):
    """A stacked batch through its folded rulebook (the default build): each sample equals its
    own convolution and the dense lax conv, and slicing the folded lists per sample (a vmap over
    the rulebook) is refused with a clear error (the default dataflow in the default run); with
    --runslow also the other dataflows, the gradients (equal to the vmapped build's) and two
    batch axes."""
    from ssconv_jax.core import rulebook as R
    from ssconv_jax.core.rulebook import build_policy

    monkeypatch.setattr(R, "FOLD_MIN_ROWS", 0)  # fold even this small batch
    sts, xs = zip(*[random_sparse("2x0e", density=d, seed=s) for s, d in ((7, 0.3), (8, 0.1))],
                  strict=True)
    batch = jax.tree.map(lambda *a: jnp.stack(a), *sts)
    K = np.random.default_rng(1).normal(size=(3, 3, 3, 2, 2)).astype(np.float32)
    rb = sj.conv_rulebook(batch)
    assert rb.folded == 2
    for df in dataflows:
        y = sj.sparse_conv(batch, K, rulebook=rb, dataflow=df)
        for i, (s, x) in enumerate(zip(sts, xs, strict=True)):
            ref = dense_conv(x, K) * (np.abs(x).sum(-1, keepdims=True) > 0)
            np.testing.assert_allclose(y.to_dense()[i], ref, atol=2e-5)
            np.testing.assert_allclose(y.features[i], sj.sparse_conv(s, K, dataflow=df).features,
                                       atol=2e-6)
    with pytest.raises(ValueError, match="fold a batch of 2"):
        jax.vmap(lambda f, r: sj.apply_rulebook(f, r, K))(batch.features, rb)
    if DEFAULT_DATAFLOW in dataflows:  # gradients and two batch axes: in the --runslow case
        return
    with build_policy("vmapped"):
        old = sj.conv_rulebook(batch)

    def loss(f, k, r):
        return jnp.sum(jnp.sin(sj.apply_rulebook(f, r, k)))

    got = jax.grad(loss, argnums=(0, 1))(batch.features, K, rb)
    want = jax.grad(loss, argnums=(0, 1))(batch.features, K, old)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)  # the same lists, merged or folded: the same bits
    two = jax.tree.map(lambda a: jnp.stack([a, a[::-1]]), batch)  # (2, 2, capacity)
    y2 = sj.sparse_conv(two, K).features
    one = sj.sparse_conv(batch, K).features
    np.testing.assert_allclose(y2[0], one, atol=2e-6)
    np.testing.assert_allclose(y2[1], one[::-1], atol=2e-6)


@pytest.mark.parametrize("folded", [False, True])
def test_rows_that_are_not_sites_come_out_as_zeros(folded, monkeypatch):
    """apply_rulebook zeroes every row that is not an output site, whatever the input holds
    there: every dataflow, one sample and a folded stacked batch, submanifold and dilating."""
    from ssconv_jax.core import rulebook as R

    if folded:
        monkeypatch.setattr(R, "FOLD_MIN_ROWS", 0)
    sts = [random_sparse("2x0e", density=0.2, seed=s)[0] for s in (3, 4)]
    st = jax.tree.map(lambda *a: jnp.stack(a), *sts) if folded else sts[0]
    garbage = st.features + jnp.where(st.mask[..., None], 0.0, 7.0)  # non-zero padding rows
    K = np.random.default_rng(1).normal(size=(3, 3, 3, 2, 3)).astype(np.float32)
    for mode in ("submanifold",) if folded else ("submanifold", "dilating"):
        rb = sj.conv_rulebook(st, 3, mode, FULL)
        assert bool(rb.folded) == folded
        for df in sj.DATAFLOWS:
            clean = np.asarray(sj.apply_rulebook(st.features, rb, K, df))
            dirty = np.asarray(sj.apply_rulebook(garbage, rb, K, df))
            out_mask = np.asarray(rb.out_mask)
            assert np.all(dirty[~out_mask] == 0), (mode, df)
            np.testing.assert_allclose(dirty, clean, rtol=0, atol=1e-5, err_msg=f"{mode} {df}")
            assert np.abs(clean[out_mask]).max() > 0.5
