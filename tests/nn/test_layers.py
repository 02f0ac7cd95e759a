"""Layers and a small network: exact equivariance under the 24 grid rotations, padding."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_dense

import ssconv_jax as sj
from ssconv_jax.models import SSConvNet
from ssconv_jax.nn import AvgPool, FieldDropout, SSConvBlock, SteerableBatchNorm

# its module-scoped (or cached) runs and networks are built once: keep its tests on one worker
pytestmark = pytest.mark.xdist_group("nn_net")

L3 = sj.steerable_irreps((2, 1, 1, 1))  # l up to 3
G = 8  # even grid: 2^3 pooling is exact under grid rotations
CAPACITY = 96


def _cloud(seed=0, density=0.1, capacity=CAPACITY):
    x = random_dense((G, G, G), 4, density, seed)
    return sj.SparseTensor.from_dense(x, capacity, "4x0e")


@pytest.fixture(scope="module")
def net_and_vars():
    # 5 blocks, two pools, irreps up to l = 3; per-sample dropout masks, so that training-mode
    # passes are exactly equivariant too (per-site masks move with the sites: equivariant in
    # distribution only)
    net = SSConvNet(stages=[[L3, L3], [L3, L3], ["4x0e+1x1o"]], dropout=0.1, dropout_per="sample")
    st = _cloud()
    variables = jax.jit(lambda k, s: net.init(k, s, train=False))(jax.random.PRNGKey(0), st)
    return net, variables


@pytest.fixture(scope="module")
def apply_fns(net_and_vars):
    net, variables = net_and_vars

    @jax.jit
    def eval_fn(st):
        return tuple(net.apply(variables, st, train=False))

    @jax.jit
    def train_fn(st):
        out, _ = net.apply(variables, st, train=True, mutable=["batch_stats"],
                           rngs={"dropout": jax.random.PRNGKey(7)})
        return tuple(out)

    return eval_fn, train_fn


def test_network_exactly_equivariant_eval_and_train(apply_fns):
    eval_fn, train_fn = apply_fns
    st = _cloud(seed=1)
    out = eval_fn(st)
    assert [int(o.num_active) > 0 for o in out] == [True] * 3
    assert float(jnp.max(jnp.abs(out[-1].features))) > 1e-3  # not trivially zero
    for fn in (eval_fn, train_fn):
        err = sj.assert_equivariant(fn, st, atol=1e-5, rtol=1e-5)
        assert len(err["per_rotation"]) == 24


def test_equivariance_check_detects_a_broken_layer(apply_fns):
    eval_fn, _ = apply_fns
    st = _cloud(seed=2)

    def broken(s):  # mixes the l = 1 components of the last level with a fixed matrix
        y = eval_fn(s)[-1]
        f = y.features.at[:, 4:7].set(y.features[:, 4:7] @ jnp.diag(jnp.array([1.0, 2.0, 3.0])))
        return y.replace(features=f)

    with pytest.raises(AssertionError, match="not equivariant"):
        sj.assert_equivariant(broken, st, atol=1e-5, rtol=1e-5)


@pytest.mark.slow  # ~15 s; core/test_conv.py::test_padding_is_inert is the default run's twin
def test_padding_rows_do_not_change_outputs_or_stats(net_and_vars):
    net, variables = net_and_vars
    x = random_dense((G, G, G), 4, 0.1, 3)
    a = sj.SparseTensor.from_dense(x, CAPACITY, "4x0e")
    b = sj.SparseTensor.from_dense(x, CAPACITY + 32, "4x0e")
    kw = dict(train=True, mutable=["batch_stats"], rngs={"dropout": jax.random.PRNGKey(1)})
    train = jax.jit(lambda s: net.apply(variables, s, **kw))
    ya, sa = train(a)
    yb, sb = train(b)
    np.testing.assert_allclose(ya[-1].to_dense(), yb[-1].to_dense(), atol=1e-5)
    for u, v in zip(jax.tree.leaves(sa), jax.tree.leaves(sb), strict=True):
        np.testing.assert_allclose(u, v, atol=1e-5)

    def loss(feats):
        y = net.apply(variables, b.replace(features=feats), train=False)
        return jnp.sum(y[-1].features ** 2)

    g = jax.jit(jax.grad(loss))(b.features)
    assert np.all(np.asarray(g)[~np.asarray(b.mask)] == 0)
    assert float(jnp.max(jnp.abs(g))) > 0


def test_batch_norm_statistics_over_active_sites_only():
    st = _cloud(seed=4).replace(irreps=sj.steerable_irreps((1, 1)))
    bn = SteerableBatchNorm()
    vs = bn.init(jax.random.PRNGKey(0), st, use_running_average=False)
    y, new = bn.apply(vs, st, use_running_average=False, mutable=["batch_stats"])
    m = np.asarray(st.mask)
    f = np.asarray(y.features)[m]
    np.testing.assert_allclose(f[:, 0].mean(), 0, atol=1e-5)
    np.testing.assert_allclose(f[:, 0].var(), 1, atol=1e-3)
    np.testing.assert_allclose((f[:, 1:] ** 2).sum(-1).mean() / 3, 1, atol=1e-3)
    assert np.all(np.asarray(y.features)[~m] == 0)
    raw = np.asarray(st.features)[m]
    expected = 0.99 * 0 + 0.01 * raw[:, 0].mean()
    np.testing.assert_allclose(new["batch_stats"]["mean"][0], expected, rtol=1e-4)


def test_batched_network_equals_loop(net_and_vars):
    net, variables = net_and_vars
    sts = [_cloud(seed=s) for s in (5, 6)]
    batch = jax.tree.map(lambda *a: jnp.stack(a), *sts)
    apply = jax.jit(lambda s: net.apply(variables, s, train=False))
    yb = apply(batch)
    for i, s in enumerate(sts):
        y = apply(s)
        np.testing.assert_allclose(yb[-1].to_dense()[i], y[-1].to_dense(), atol=1e-5)


def test_avg_pool_equals_dense_average_pooling():
    x = random_dense((G, G, G), 3, 0.1, 8)
    st = sj.SparseTensor.from_dense(x, CAPACITY)
    y = AvgPool()(st)
    ref = jax.lax.reduce_window(x, 0.0, jax.lax.add, (2, 2, 2, 1), (2, 2, 2, 1), "VALID") / 8
    np.testing.assert_allclose(y.to_dense(), ref, atol=1e-6)
    assert y.spatial_shape == (4, 4, 4)
    assert int(y.num_active) == int((np.abs(np.asarray(ref)).sum(-1) > 0).sum())


def test_field_dropout_drops_whole_fields_and_gate_layout():
    st = _cloud(seed=9).replace(irreps=sj.steerable_irreps((1, 1)))
    y = FieldDropout(0.5, per="sample").apply({}, st, deterministic=False,
                                              rngs={"dropout": jax.random.PRNGKey(3)})
    f = np.asarray(y.features)[np.asarray(st.mask)]
    kept = [np.any(f[:, 0] != 0), np.any(f[:, 1:] != 0)]
    for k, sl in zip(kept, [slice(0, 1), slice(1, 4)], strict=True):
        # a field is either kept everywhere (scaled by 2) or zero everywhere
        ref = np.asarray(st.features)[np.asarray(st.mask)][:, sl]
        np.testing.assert_allclose(f[:, sl], 2 * ref if k else 0 * ref, atol=1e-6)
    assert str(sj.gate_irreps("2x0e+1x1o+2x2e")) == "2x0e+3x0e+1x1o+2x2e"
    with pytest.raises(ValueError, match="gate"):
        sj.gate(jnp.zeros((3, 5)), "2x0e+1x1o")


def test_site_dropout_draws_per_site_and_field_independently_of_rows_and_capacity():
    st = _cloud(seed=11).replace(irreps=sj.steerable_irreps((1, 1)))  # 1x0e + 1x1o
    drop = FieldDropout(0.3)  # per="site", the original's
    rngs = {"dropout": jax.random.PRNGKey(5)}
    y = drop.apply({}, st, deterministic=False, rngs=rngs)
    # the same sites in another row order, with more padding rows: the same mask per site
    perm = np.random.default_rng(0).permutation(CAPACITY)
    big = sj.SparseTensor.from_dense(st.to_dense(), CAPACITY + 40, st.irreps)
    yb = drop.apply({}, big, deterministic=False, rngs=rngs)
    shuffled = st.replace(coords=st.coords[perm], features=st.features[perm], mask=st.mask[perm])
    ys = drop.apply({}, shuffled, deterministic=False, rngs=rngs)
    np.testing.assert_allclose(np.asarray(yb.to_dense()), np.asarray(y.to_dense()), atol=1e-6)
    np.testing.assert_allclose(np.asarray(ys.to_dense()), np.asarray(y.to_dense()), atol=1e-6)
    f, x = np.asarray(y.features)[np.asarray(st.mask)], np.asarray(st.features)[np.asarray(st.mask)]
    vec_kept = np.any(f[:, 1:4] != 0, axis=1)
    # a vector field is kept or dropped whole, at each site on its own
    np.testing.assert_allclose(f[vec_kept, 1:4], x[vec_kept, 1:4] / 0.7, rtol=1e-5)
    assert 0 < (~vec_kept).sum() < len(vec_kept)  # some sites drop it, others keep it
    with pytest.raises(ValueError, match="FieldDropout.per"):
        FieldDropout(0.3, per="voxel").apply({}, st, deterministic=False, rngs=rngs)


def test_block_dilating_mode_and_irreps_mismatch():
    st = _cloud(seed=10)
    block = SSConvBlock("2x0e+1x1o", mode="dilating", out_capacity=G**3, dropout=0.0)
    vs = block.init(jax.random.PRNGKey(0), st, train=False)
    y = block.apply(vs, st, train=False)
    assert int(y.num_active) > int(st.num_active)
    with pytest.raises(ValueError, match="st.irreps"):
        block.apply(vs, st.replace(features=jnp.zeros((CAPACITY, 1)), irreps=sj.steerable_irreps((1,))),
                    train=False)


def test_pooling_odd_grid_drops_no_site():
    x = np.zeros((5, 5, 5, 1), np.float32)
    x[4, 4, 4] = 1.0
    x[0, 2, 4] = 2.0
    st = sj.SparseTensor.from_dense(x, 4)
    y = sj.avg_pool(st)
    assert y.spatial_shape == (3, 3, 3)  # ceil mode where the floor size would drop row 4
    np.testing.assert_allclose(float(jnp.sum(y.features)) * 8, 3.0, rtol=1e-6)


@pytest.mark.slow  # ~5 s; an opt-in inference path (precompute_kernels), not the default
def test_precomputed_kernels_give_the_same_outputs_and_are_checked():
    from ssconv_jax.nn.conv import KERNELS, SSConv, kernel_of, precompute_kernels

    layer = SSConv(L3)
    st = _cloud(seed=2)
    variables = jax.jit(layer.init)(jax.random.PRNGKey(3), st)
    assert KERNELS not in variables  # init records nothing: training never sees a stale kernel
    pre = precompute_kernels(layer, variables, st)
    stored = pre[KERNELS]["kernel"]
    zeroed = {**pre, KERNELS: {"kernel": jnp.zeros_like(stored)}}

    @jax.jit
    def run(v, pre, zeroed, st):  # one compile for the three applies
        return (layer.apply(v, st).features, layer.apply(pre, st).features,
                layer.apply(zeroed, st).features, kernel_of(v["params"], layer, st.irreps))

    want, got, zero, kernel = run(variables, pre, zeroed, st)
    np.testing.assert_allclose(np.asarray(stored), np.asarray(kernel), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-6)
    assert float(jnp.max(jnp.abs(want))) > 1e-3
    # the stored kernel is what runs (not rebuilt from the weights) ...
    assert float(jnp.max(jnp.abs(zero))) == 0.0
    # ... and one of the wrong shape is refused, naming the collection (at trace time)
    bad = {**pre, KERNELS: {"kernel": stored[..., :-1]}}
    with pytest.raises(ValueError, match="kernels"):
        jax.eval_shape(layer.apply, bad, st)
