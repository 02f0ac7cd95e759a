"""The four convolution variants (models/variants.py): equal where they must be, parameter
ratios, equivariance of the steerable ones, and their use in the pose network."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ssconv_jax.core.conv import sparse_conv
from ssconv_jax.core.equivariance import equivariance_error, grid_rotations
from ssconv_jax.core.pool import avg_pool
from ssconv_jax.core.sparse import SparseTensor
from ssconv_jax.models.backbones import BACKBONES, BackboneSpec
from ssconv_jax.models.baselines import dense_avg_pool, dense_conv, make_backbone, plain_irreps
from ssconv_jax.models.category import CategoryPoseNet
from ssconv_jax.models.configs import CategoryPoseConfig, InstancePoseConfig, tracking_config
from ssconv_jax.models.instance import InstancePoseNet
from tests.pose_helpers import N_POINTS, TINY_SPEC, batch_of, nested, surface_cloud, tiny_config

# its module-scoped (or cached) runs and networks are built once: keep its tests on one worker
pytestmark = pytest.mark.xdist_group("baselines")

SPEC = BackboneSpec("tiny2", (((1, 1, 1, 1),), ((1, 1, 1, 1), (1, 1, 1, 1)), ((2, 2, 2, 2),)),
                    residual=True)
CAPS = (40, 40, 40)
ROTS = grid_rotations()[[0, 5, 11, 17]]


def _cloud(seed, n=34, grid=8):
    r = np.random.default_rng(seed)
    c = np.unique(r.integers(1, grid - 1, (n + 20, 3)), axis=0)[:n]
    return SparseTensor.from_coords(c, r.normal(size=(len(c), 4)).astype(np.float32), (grid,) * 3,
                                    capacity=40)


@functools.lru_cache(maxsize=None)
def _batch():
    return jax.tree.map(lambda *x: jnp.stack(x), _cloud(0), _cloud(1))


@functools.lru_cache(maxsize=None)
def _net(variant, masked=False):
    """(variables, jitted train-mode apply -> levels) of a variant on the tiny residual spec."""
    m = make_backbone(variant, SPEC, CAPS, dropout=0.0, masked=masked, dataflow="table")
    variables = jax.jit(lambda k, b: m.init(k, b, train=False))(jax.random.PRNGKey(0), _batch())

    @jax.jit
    def apply(v, st):
        return m.apply(v, st, train=True, mutable=["batch_stats"])[0]
    return variables, apply


def _active(levels):
    return [np.where(np.asarray(x.mask)[..., None], np.asarray(x.features), 0) for x in levels]


def test_single_layer_dense_conv_masked_to_active_sites_equals_sparse_conv():
    st = _cloud(3)
    k = jax.random.normal(jax.random.PRNGKey(1), (3, 3, 3, 4, 5))
    sparse = sparse_conv(st, k, dataflow="table").to_dense()
    dense = dense_conv(st.to_dense()[None], k)[0]
    occ = np.asarray(jnp.any(st.to_dense() != 0, -1))
    np.testing.assert_allclose(np.where(occ[..., None], dense, 0), sparse, atol=1e-5)
    # ... and they differ off the active set (the dense conv spreads features): the comparison is real
    assert float(jnp.max(jnp.abs(jnp.where(occ[..., None], 0, dense)))) > 1e-2
    # dense 2^3 average pooling = sparse avg_pool (divide by the window) at the pooled sites
    np.testing.assert_allclose(avg_pool(st).to_dense(), dense_avg_pool(st.to_dense()[None])[0], atol=1e-6)


# ~15 s each (two networks compile); the single-layer twin above is in the default run
@pytest.mark.parametrize("dense, sparse", [pytest.param("st", "ss", marks=pytest.mark.slow),
                                           pytest.param("dense", "sp", marks=pytest.mark.slow)])
def test_masked_dense_network_equals_sparse_network_at_active_sites(dense, sparse):
    vs, apply_s = _net(sparse)
    vd, apply_d = _net(dense, masked=True)
    # same parameter trees: one set of parameters runs through both dataflows
    assert jax.tree.structure(vs) == jax.tree.structure(vd)
    a, b = _active(apply_s(vs, _batch())), _active(apply_d(vs, _batch()))
    for x, y in zip(a, b, strict=True):
        assert np.abs(x).max() > 0.1
        np.testing.assert_allclose(y, x, atol=2e-4, rtol=2e-4)
    # the truly dense network (default) computes something else off and hence on the active set
    _, apply_full = _net(dense)
    c = _active(apply_full(vs, _batch()))
    assert max(float(np.abs(x - y).max()) for x, y in zip(a, c, strict=True)) > 1e-2


# ss (~15 s) is --runslow: the SS network's grid-rotation check of the default run is
# tests/nn/test_layers.py (eval and train mode); sp is the control (~9 s): the check can fail
@pytest.mark.parametrize("variant, equivariant", [
    pytest.param("ss", True, marks=pytest.mark.slow), ("st", True),
    pytest.param("sp", False, marks=pytest.mark.slow)])
def test_grid_rotation_equivariance(variant, equivariant):
    v, apply = _net(variant)
    err = equivariance_error(lambda x: tuple(apply(v, x)), _batch(), ROTS)
    if equivariant:
        assert err["max_rel"] < 2e-5, err
    else:
        assert err["max_rel"] > 1e-2, err


# basis elements per (l_in, l_out) for s = 3 (REFERENCE.md, the original's table)
_N_BASIS = np.array([[2, 1, 1, 1], [1, 4, 3, 2], [1, 3, 5, 3], [1, 2, 3, 5]])


def _expected_counts(spec):
    """(steerable, ordinary) backbone parameter counts from the layer plan alone."""
    steer = plain = 0
    m_in, c_in = np.array([4, 0, 0, 0]), 4
    for stage in spec.stages:
        for m in stage:
            m = np.asarray(m)
            m_conv = m.copy()
            m_conv[0] += m[1:].sum()  # gate scalars
            steer += int(m_in @ _N_BASIS @ m_conv) + int(m_conv.sum() + m_conv[0])  # + norm
            c = int(m @ [1, 3, 5, 7])
            plain += 27 * c_in * c + 2 * c
            m_in, c_in = m, c
    return steer, plain


def test_parameter_counts():
    """ss == st and sp == dense exactly, and both equal the count from the layer plan: the
    steerable basis leaves sum_pairs m_in m_out n_basis weights per layer where an ordinary
    kernel has 27 C_in C_out, ~125x more for the Plain12 backbone (the paper's 7x, 3.6 M vs
    26.2 M, counts whole networks, whose heads are not steerable)."""
    spec = BACKBONES["plain12"]
    st = SparseTensor(jnp.zeros((1, 8, 3), jnp.int32), jnp.zeros((1, 8, 4)), jnp.ones((1, 8), bool),
                      jnp.zeros((1,), bool), plain_irreps((4,)), (8, 8, 8))

    def count(variant):
        m = make_backbone(variant, spec, dropout=0.0)
        shapes = jax.eval_shape(lambda: m.init(jax.random.PRNGKey(0), st, train=False))["params"]
        return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(shapes))

    n = {v: count(v) for v in ("ss", "st", "sp", "dense")}
    steer, plain = _expected_counts(spec)
    assert n == {"ss": steer, "st": steer, "sp": plain, "dense": plain}
    assert 100 < plain / steer < 150, n


def test_variant_in_the_pose_network():
    cfg = tiny_config(variant="st", two_stage=False, head="mlp", head_hidden=(8,), grid=8, voxel_size=0.04)
    net = InstancePoseNet(cfg)
    args = batch_of([surface_cloud(0), surface_cloud(1)], [0, 1])
    v = jax.jit(lambda k: net.init({"params": k, "dropout": k}, *args, train=False))(jax.random.PRNGKey(0))
    out = jax.jit(lambda v: net.apply(v, *args, train=False))(v)  # jitted: eager dense convs are slow
    assert out["R"].shape == (2, 3, 3) and np.all(np.isfinite(out["t"]))
    with pytest.raises(ValueError, match="encoder.variant 'sp': only one stage"):
        InstancePoseConfig.from_dict({"encoder": {"variant": "sp"}})
    with pytest.raises(ValueError, match="EncoderConfig.variant: unknown 'nope'"):
        InstancePoseConfig.from_dict({"encoder": {"variant": "nope"}, "steering": None})


@pytest.mark.parametrize("variant", ["sp", "dense"])
def test_category_and_tracking_nets_build_the_requested_backbone(variant):
    """CategoryPoseConfig(variant=...) used to be accepted and silently build SS-Conv: the
    encoder now builds the variant's backbone (its parameter count says which), and two stages
    with a non-SS backbone are refused."""
    def n_params(cfg):
        args = batch_of([surface_cloud(0), surface_cloud(1)], [0, 1])
        shapes = jax.eval_shape(lambda: CategoryPoseNet(cfg).init(
            {"params": jax.random.PRNGKey(0), "dropout": jax.random.PRNGKey(1)}, *args, train=False))
        return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(shapes["params"]["encoder"]))

    flat = dict(object_ids=(1, 6), backbone=TINY_SPEC, voxel_size=0.02, grid=16, n_points=N_POINTS,
                head="mlp", head_hidden=(8,), dropout=0.0, two_stage=False)
    ss = n_params(CategoryPoseConfig.from_dict(nested(**flat)))
    other = n_params(CategoryPoseConfig.from_dict(nested(**flat, variant=variant)))
    tracking = tracking_config(encoder={"backbone": TINY_SPEC, "grid": 16, "variant": variant})
    assert tracking.encoder.variant == variant
    assert n_params(tracking) == other != ss
    with pytest.raises(ValueError, match=f"encoder.variant '{variant}': only one stage"):
        CategoryPoseConfig.from_dict(nested(**{**flat, "two_stage": True}, variant=variant))
