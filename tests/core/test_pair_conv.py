"""The chunked "gather_scatter" dataflow (core/pair_conv.py) against a full-length pass written
here (bit-identical where the GEMMs have the same shapes; with many small chunks and a partial
last one equal up to rounding), the folded stacked batch equal to each sample's own pass, and
its custom VJP against autodiff of the reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import FULL, random_sparse

import ssconv_jax as sj
from ssconv_jax.core import pair_conv as pc


def _full_length_pass(features, rb, kernel):
    """What the dataflow computed before chunking: the centre as a matmul (submanifold), then per
    offset in raster order one GEMM over the offset's whole (static-length) pair list and one
    scatter-add. GEMMs of the same shape as the chunked pass's when a list fits one chunk.
    Every offset's list, those after a submanifold centre swapped from those before it."""
    cap_out = rb.out_capacity
    W = rb.num_offsets
    centre = W // 2 if rb.submanifold else None
    out = features @ kernel[centre] if centre is not None else jnp.zeros((cap_out, kernel.shape[-1]))
    ins, outs = rb.offset_lists()
    for o in range(W):
        if o != centre:
            y = features.at[ins[o]].get(mode="fill", fill_value=0) @ kernel[o]
            out = out.at[outs[o]].add(y, mode="drop")
    return out


def _case(mode, seed=0):
    st, _ = random_sparse("3x0e", density=0.25, seed=seed)
    rb = sj.conv_rulebook(st, 3, mode, FULL)
    k = jax.random.normal(jax.random.key(seed), (27, 3, 4))
    return st, rb, k


@pytest.mark.parametrize("mode", ["submanifold", "dilating"])
def test_chunked_pass_equals_full_length_pass(mode, monkeypatch):
    st, rb, k = _case(mode)
    assert int(np.max(np.asarray(rb.counts))) > 7  # several chunks per offset below
    ref = _full_length_pass(st.features, rb, k)
    y = pc.pair_conv(st.features, k, rb.in_idx, rb.out_idx, rb.counts,
                     submanifold=rb.submanifold, cap_out=rb.out_capacity)
    np.testing.assert_array_equal(y, ref)  # one chunk: the same GEMMs, the same bits
    for chunk in (3, 7):  # many chunks and a partial last one: tiny GEMMs may round differently
        monkeypatch.setattr(pc, "CHUNK_ROWS", chunk)
        y = pc.pair_conv(st.features, k, rb.in_idx, rb.out_idx, rb.counts,
                         submanifold=rb.submanifold, cap_out=rb.out_capacity)
        np.testing.assert_allclose(y, ref, rtol=0, atol=1e-5)


def test_folded_batch_equals_each_sample():
    cases = [_case("submanifold", seed) for seed in (1, 2, 3)]
    feats = jnp.stack([st.features for st, _, _ in cases])
    rbs = jax.tree.map(lambda *a: jnp.stack(a), *[rb for _, rb, _ in cases])
    k = cases[0][2]
    y = pc.pair_conv_batched(feats, k, rbs.in_idx, rbs.out_idx, rbs.counts, submanifold=True,
                             cap_out=rbs.out_capacity)
    for i, (st, rb, _) in enumerate(cases):
        # to rounding: GEMMs over the folded rows (another M) may round differently on XLA:CPU
        np.testing.assert_allclose(y[i], _full_length_pass(st.features, rb, k), rtol=0, atol=1e-5)
        assert float(jnp.max(jnp.abs(y[i]))) > 1.0  # outputs that can be wrong


def test_submanifold_lists_are_the_offsets_before_the_centre():
    st, rb, k = _case("submanifold", seed=7)
    assert rb.num_lists == 13 and rb.in_idx.shape[0] == 13
    full_in, full_out = rb.offset_lists()
    with pytest.raises(ValueError, match="in_idx lists 27 offsets"):
        pc.pair_conv(st.features, k, full_in, full_out, rb.counts, submanifold=True,
                     cap_out=rb.out_capacity)
    # the swapped lists give the offsets after the centre: the full lists through the general
    # (non-submanifold) path with the centre's pairs added as a matmul are the same conv
    y = pc.pair_conv(st.features, k, rb.in_idx, rb.out_idx, rb.counts, submanifold=True,
                     cap_out=rb.out_capacity)
    k_off = k.at[13].set(0)
    counts = rb.counts.at[13].set(0)
    y_full = pc.pair_conv(st.features, k_off, full_in, full_out, counts, submanifold=False,
                          cap_out=rb.out_capacity) + st.features @ k[13]
    np.testing.assert_allclose(y, y_full, rtol=0, atol=1e-5)
    assert float(jnp.max(jnp.abs(y))) > 1.0


@pytest.mark.parametrize("mode", ["submanifold", "dilating"])
def test_custom_vjp_matches_autodiff_of_the_reference(mode, monkeypatch):
    monkeypatch.setattr(pc, "CHUNK_ROWS", 6)
    st, rb, k = _case(mode, seed=4)
    w = jax.random.normal(jax.random.key(9), (rb.out_capacity, 4))

    def loss(f, kk, conv):
        return jnp.sum(jnp.sin(conv(f, kk)) * w)

    def ours(f, kk):
        return pc.pair_conv(f, kk, rb.in_idx, rb.out_idx, rb.counts,
                            submanifold=rb.submanifold, cap_out=rb.out_capacity, chunk="fixed")

    got = jax.grad(loss, argnums=(0, 1))(st.features, k, ours)
    want = jax.grad(loss, argnums=(0, 1))(st.features, k,
                                         lambda f, kk: _full_length_pass(f, rb, kk))
    for a, b in zip(got, want, strict=True):
        assert float(jnp.max(jnp.abs(b))) > 0.1  # a gradient that can be wrong
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def _gradients_agree(conv, f, k, w, tol):
    """Gradients (features, kernel) of sum(sin(conv(f, k, variant)) * w) for variant True
    against False: equal to ``tol`` and non-trivial. Returns the True variant's."""
    def loss(ff, kk, variant):
        return jnp.sum(jnp.sin(conv(ff, kk, variant)) * w)

    got = jax.grad(loss, argnums=(0, 1))(f, k, True)
    want = jax.grad(loss, argnums=(0, 1))(f, k, False)
    for a, b in zip(got, want, strict=True):
        assert float(jnp.max(jnp.abs(b))) > 0.1  # a gradient that can be wrong
        np.testing.assert_allclose(a, b, rtol=tol, atol=tol)
    return got


def test_out_mask_zeroes_non_sites_forward_and_backward(monkeypatch):
    """The mask applied inside the op (on the centre's matmul) against masking its result: the
    same outputs and gradients, with garbage in the features' padding rows."""
    monkeypatch.setattr(pc, "CHUNK_ROWS", 6)
    st, rb, k = _case("submanifold", seed=6)
    mask = np.asarray(rb.out_mask)
    assert 0 < mask.sum() < mask.size
    f = st.features + jnp.where(st.mask[:, None], 0.0, 3.0)  # non-zero padding rows
    w = jax.random.normal(jax.random.key(2), (rb.out_capacity, 4))

    def conv(ff, kk, inside):
        y = pc.pair_conv(ff, kk, rb.in_idx, rb.out_idx, rb.counts, submanifold=True,
                         cap_out=rb.out_capacity, chunk="fixed",
                         out_mask=rb.out_mask if inside else None)
        return y if inside else jnp.where(rb.out_mask[:, None], y, 0)

    y = conv(f, k, True)
    assert float(jnp.max(jnp.abs(conv(f, k, False) - y))) == 0.0
    assert not np.any(np.asarray(y)[~mask]) and float(jnp.max(jnp.abs(y))) > 1.0
    unmasked = pc.pair_conv(f, k, rb.in_idx, rb.out_idx, rb.counts, submanifold=True,
                            cap_out=rb.out_capacity)
    assert np.any(np.asarray(unmasked)[~mask])  # without the mask, padding rows hold products

    got = _gradients_agree(conv, f, k, w, tol=1e-6)
    assert not np.any(np.asarray(got[0])[~mask])  # padding rows get no feature gradient


def test_centre_rows_equal_the_masked_centre_forward_and_backward(monkeypatch):
    """The centre done over a list of the sites (``centre_rows``, a folded rulebook's ``rows``)
    against the masked matmul over every row: the same outputs and gradients, with garbage in
    the features' padding rows and the sites out of row order (padding rows among them), in
    several chunks and a partial last one."""
    monkeypatch.setattr(pc, "CHUNK_ROWS", 6)
    st, rb, k = _case("submanifold", seed=8)
    n = st.capacity
    perm = np.random.default_rng(3).permutation(n)  # padding rows spread among the sites
    f = (st.features + jnp.where(st.mask[:, None], 0.0, 3.0))[perm]
    mask = rb.out_mask[perm]
    inv = np.argsort(perm)
    ins = jnp.where(rb.in_idx < n, jnp.asarray(inv)[jnp.minimum(rb.in_idx, n - 1)], n)
    outs = jnp.where(rb.out_idx < n, jnp.asarray(inv)[jnp.minimum(rb.out_idx, n - 1)], n)
    sites = np.flatnonzero(np.asarray(mask))
    assert 6 < len(sites) < n and len(sites) % 6  # several chunks, the last one partial
    rows = jnp.asarray(np.r_[sites, np.full(n - len(sites), n)], jnp.int32)
    w = jax.random.normal(jax.random.key(5), (n, 4))

    def conv(ff, kk, listed):
        extra = dict(centre_rows=rows) if listed else dict(out_mask=mask)
        return pc.pair_conv(ff, kk, ins, outs, rb.counts, submanifold=True, cap_out=n,
                            chunk="fixed", **extra)

    y = conv(f, k, True)
    np.testing.assert_allclose(y, conv(f, k, False), rtol=0, atol=1e-6)
    assert not np.any(np.asarray(y)[~np.asarray(mask)]) and float(jnp.max(jnp.abs(y))) > 1.0

    got = _gradients_agree(conv, f, k, w, tol=1e-5)
    assert float(jnp.max(jnp.abs(got[1][13]))) > 0.1  # the centre's slice gets its gradient


def test_chunk_rows_rule():
    # powers of two within [MIN_CHUNK_ROWS, CHUNK_ROWS], never past the list
    for P, c_in, c_out in [(8960, 32, 38), (3840, 64, 76), (512, 128, 304), (20, 4, 4)]:
        q = pc.chunk_rows(P, c_in, c_out, backend="cpu")
        assert q <= min(P, pc.CHUNK_ROWS)
        assert q == P or (q >= pc.MIN_CHUNK_ROWS and q & (q - 1) == 0)
    # wide channels on a short list: small chunks; narrow channels on a long list: large ones
    assert pc.chunk_rows(512, 128, 304, backend="cpu") <= 64
    assert pc.chunk_rows(8960, 32, 38, backend="cpu") >= 512
    assert pc.chunk_rows(8960, 32, 38, backend="gpu") == pc.CHUNK_ROWS  # only measured on CPU


@pytest.mark.parametrize("mode", ["submanifold", "dilating"])
def test_chunk_policies_agree_forward_and_backward(mode):
    st, rb, k = _case(mode, seed=5)
    w = jax.random.normal(jax.random.key(3), (rb.out_capacity, 4))

    def run(chunk):
        def loss(f, kk):
            y = pc.pair_conv(f, kk, rb.in_idx, rb.out_idx, rb.counts, submanifold=rb.submanifold,
                             cap_out=rb.out_capacity, chunk=chunk)
            return jnp.sum(jnp.sin(y) * w), y
        (_, y), g = jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)(st.features, k)
        return y, g

    ref_y, ref_g = run("fixed")
    np.testing.assert_array_equal(ref_y, _full_length_pass(st.features, rb, k))
    for chunk in ("auto", 5, 16):
        y, g = run(chunk)
        np.testing.assert_allclose(y, ref_y, rtol=0, atol=1e-5)
        for a, b in zip(g, ref_g, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="chunk"):
        run("nope")


def test_chunking_context_selects_the_policy_at_trace_time():
    st, rb, k = _case("submanifold", seed=6)
    seen = []
    real = pc._pair_conv

    def spy(*args):
        seen.append(args[-1])  # the resolved chunk size (a static argument)
        return real(*args)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pc, "_pair_conv", spy)
        with pc.chunking("fixed"):
            assert pc.current_chunking() == "fixed"
            sj.apply_rulebook(st.features, rb, k, "gather_scatter")
        assert pc.current_chunking() == "auto"
        sj.apply_rulebook(st.features, rb, k, "gather_scatter")
    P = rb.in_idx.shape[-1]
    assert seen == [pc.CHUNK_ROWS, pc.chunk_rows(P, 3, 4)]
    with pytest.raises(ValueError, match="policy"):
        with pc.chunking("nope"):
            pass
