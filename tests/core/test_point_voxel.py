"""Voxelisation and Tensor-to-Point interpolation against independent checks."""

import e3nn_jax as e3nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from ssconv_jax.core.equivariance import grid_rotations, rotate_sparse
from ssconv_jax.core.point_voxel import trilinear_interpolate, voxelize
from ssconv_jax.core.sparse import SparseTensor

_vox = jax.jit(voxelize, static_argnames=("voxel_size", "spatial_shape", "capacity", "irreps"))


def test_voxelize_matches_numpy():
    rng = np.random.default_rng(0)
    pts = (rng.normal(size=(300, 3)) * 0.04).astype(np.float32)
    pts[:5] += 1.0  # far outside a 16^3 grid of 1 cm voxels
    feats = rng.normal(size=(300, 2)).astype(np.float32)
    valid = np.ones(300, bool)
    valid[-7:] = False
    vg = _vox(pts, feats, valid, voxel_size=0.01, spatial_shape=(16, 16, 16))
    origin = np.asarray(vg.origin)
    centroid = pts[valid].mean(0)
    np.testing.assert_allclose(origin, centroid - 0.08, atol=1e-6)
    idx = np.floor((pts - origin) / 0.01).astype(int)
    ok = valid & np.all((idx >= 0) & (idx < 16), axis=1)
    assert int(vg.n_dropped) == int((valid & ~ok).sum()) >= 5
    uniq = np.unique(idx[ok], axis=0)
    st = vg.st
    assert int(st.num_active) == len(uniq)
    coords = np.asarray(st.coords)[np.asarray(st.mask)]
    assert {tuple(c) for c in coords} == {tuple(c) for c in uniq}
    row = np.asarray(vg.point_row)
    assert np.all(row[~ok] == -1)
    np.testing.assert_array_equal(np.asarray(st.coords)[row[ok]], idx[ok])
    for r in range(int(st.num_active)):
        np.testing.assert_allclose(np.asarray(st.features)[r], feats[ok & (row == r)].mean(0), atol=1e-5)
    # a capacity below the occupied voxels raises eagerly and is a flag under jit
    small = _vox(pts, feats, valid, voxel_size=0.01, spatial_shape=(16, 16, 16), capacity=8)
    assert bool(small.st.overflow)


def test_voxelize_drops_and_counts_non_finite_points():
    """One NaN and one inf point: the grid is that of the cloud without them (the centroid does
    not become NaN, the cloud does not collapse into one voxel) and both are counted."""
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.1, 0.1, (20, 3)).astype(np.float32)
    feats = rng.normal(size=(20, 2)).astype(np.float32)
    valid = np.ones(20, bool)
    ref = voxelize(pts[:18], feats[:18], valid[:18], 0.02, (16, 16, 16))
    bad = pts.copy()
    bad[18, 1], bad[19, 0] = np.nan, np.inf
    out = voxelize(bad, feats, valid, 0.02, (16, 16, 16))
    assert int(out.n_dropped) == 2 and int(ref.n_dropped) == 0
    assert int(out.st.mask.sum()) == int(ref.st.mask.sum()) > 1
    np.testing.assert_allclose(np.asarray(out.origin), np.asarray(ref.origin), atol=1e-7)
    np.testing.assert_array_equal(np.asarray(out.point_row)[18:], [-1, -1])
    assert np.isfinite(np.asarray(out.st.features)).all()


def test_voxelize_bad_input():
    with pytest.raises(ValueError, match="points"):
        voxelize(np.zeros((4, 2)), np.zeros((4, 1)), np.ones(4, bool), 0.01)
    with pytest.raises(ValueError, match="voxel_size"):
        voxelize(np.zeros((4, 3)), np.zeros((4, 1)), np.ones(4, bool), 0.0)
    with pytest.raises(ValueError, match="features"):
        voxelize(np.zeros((4, 3)), np.zeros((3, 1)), np.ones(4, bool), 0.01)


def test_trilinear_equals_dense_interpolation_on_a_full_grid():
    rng = np.random.default_rng(1)
    grid = rng.normal(size=(5, 6, 7, 2)).astype(np.float32)
    st = SparseTensor.from_dense(grid + 100.0, capacity=5 * 6 * 7)  # every site active
    st = st.with_features(st.features - 100.0)
    # points whose 8 surrounding centres all lie inside the grid
    g = rng.uniform([0.5, 0.5, 0.5], [4.5, 5.5, 6.5], size=(50, 3)).astype(np.float32)
    ours, wsum = trilinear_interpolate(st, jnp.asarray(g))
    ref = np.stack([map_coordinates(grid[..., c], (g - 0.5).T, order=1) for c in range(2)], -1)
    np.testing.assert_allclose(np.asarray(ours), ref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(wsum), 1.0, atol=1e-5)


def test_trilinear_renormalises_over_active_sites_and_commutes_with_grid_rotations():
    rng = np.random.default_rng(2)
    irreps = e3nn.Irreps("2x0e + 1x1o + 1x2e")
    coords = np.unique(rng.integers(0, 8, size=(40, 3)), axis=0)
    feats = rng.normal(size=(len(coords), irreps.dim)).astype(np.float32)
    st = SparseTensor.from_coords(coords, feats, (8, 8, 8), irreps, capacity=64)
    # each query sits inside an active voxel, so its weights never vanish
    g = coords[:20] + rng.uniform(0.05, 0.95, size=(20, 3))
    f, wsum = trilinear_interpolate(st, jnp.asarray(g, jnp.float32))
    assert np.all(np.asarray(wsum) >= 0.125 - 1e-6)
    for R in grid_rotations()[1:6]:
        rst = rotate_sparse(st, R)
        gr = (g - 4.0) @ R.T + 4.0  # rotate about the grid centre
        fr, _ = trilinear_interpolate(rst, jnp.asarray(gr, jnp.float32))
        D = np.asarray(irreps.D_from_matrix(jnp.asarray(R, jnp.float32)))
        np.testing.assert_allclose(np.asarray(fr), np.asarray(f) @ D.T, atol=1e-5)


def test_nearest3_matches_brute_force_knn_and_commutes_with_grid_rotations():
    from ssconv_jax.core.point_voxel import nearest3_interpolate

    rng = np.random.default_rng(4)
    irreps = e3nn.Irreps("1x0e + 1x1o")
    coords = np.unique(rng.integers(0, 8, size=(150, 3)), axis=0)  # dense: neighbours are close
    feats = rng.normal(size=(len(coords), irreps.dim)).astype(np.float32)
    st = SparseTensor.from_coords(coords, feats, (8, 8, 8), irreps, capacity=len(coords))
    g = (coords[:30] + rng.uniform(0.05, 0.95, size=(30, 3))).astype(np.float32)
    ours, used = nearest3_interpolate(st, jnp.asarray(g))
    d = np.linalg.norm(coords[None] + 0.5 - g[:, None], axis=-1)
    for i in range(len(g)):
        nn3 = np.argsort(d[i])[:3]
        if d[i, nn3[-1]] > 1.5:  # outside the searched 3^3 block: not comparable
            continue
        w = 1.0 / d[i, nn3]
        np.testing.assert_allclose(np.asarray(ours)[i], (w / w.sum()) @ feats[nn3], atol=1e-5)
    base = np.floor(g).astype(int)
    in_block = np.all(np.abs(coords[None] - base[:, None]) <= 1, axis=-1).sum(1)
    np.testing.assert_array_equal(np.asarray(used), np.minimum(in_block, 3))
    for R in grid_rotations()[1:4]:
        fr, _ = nearest3_interpolate(rotate_sparse(st, R), jnp.asarray((g - 4.0) @ R.T + 4.0))
        D = np.asarray(irreps.D_from_matrix(jnp.asarray(R, jnp.float32)))
        np.testing.assert_allclose(np.asarray(fr), np.asarray(ours) @ D.T, atol=1e-5)


@pytest.mark.parametrize("method", ["trilinear", pytest.param("nearest3", marks=pytest.mark.slow)])
def test_interpolation_combines_and_lookups_agree(method):  # nearest3 (not the default): --runslow
    from ssconv_jax.core import point_voxel as pv

    rng = np.random.default_rng(7)
    irreps = e3nn.Irreps("2x0e + 1x1o")
    coords = np.unique(rng.integers(0, 8, size=(60, 3)), axis=0)
    feats = rng.normal(size=(len(coords), irreps.dim)).astype(np.float32)
    st = SparseTensor.from_coords(coords, feats, (8, 8, 8), irreps, capacity=64)
    g = jnp.asarray(rng.uniform(-0.5, 8.5, size=(40, 3)), jnp.float32)  # some outside the grid
    valid = jnp.asarray(rng.random(40) < 0.9)
    interp = pv.INTERPOLATIONS[method]
    # the dense-grid lookup (default on this small grid) finds exactly the sorted search's rows
    q = jnp.asarray(rng.integers(-1, 9, size=(100, 3)), jnp.int32)
    assert pv.uses_dense_lookup(st.spatial_shape, st.capacity)
    dense = pv.lookup_sites(st, q)
    with pv.interpolation_path(lookup="sorted"):
        np.testing.assert_array_equal(dense, pv.lookup_sites(st, q))

    def value_and_grad(combine):
        def f(x):
            out, wsum = interp(st.with_features(x), g, valid, combine=combine)
            return jnp.sum(jnp.cos(out)), (out, wsum)
        (_, (out, wsum)), dx = jax.value_and_grad(f, has_aux=True)(st.features)
        return out, wsum, dx

    ref = value_and_grad("gather")
    for combine in ("matrix", "auto"):
        for a, b in zip(value_and_grad(combine), ref, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    with pv.interpolation_path(combine="gather", lookup="sorted"):
        for a, b in zip(value_and_grad(None), ref, strict=True):
            np.testing.assert_array_equal(a, b)  # the previous implementation, bit for bit
    with pytest.raises(ValueError, match="combine"):
        interp(st, g, valid, combine="nope")
