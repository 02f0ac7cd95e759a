import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_dense

import ssconv_jax as sj


def test_dense_round_trip_and_layout():
    x = random_dense((5, 6, 7), 4, 0.2)
    n = int(np.any(x != 0, -1).sum())
    st = sj.SparseTensor.from_dense(x, n + 3, "4x0e")
    assert st.coords.shape == (n + 3, 3) and st.coords.dtype == jnp.int32
    assert st.features.shape == (n + 3, 4) and st.mask.shape == (n + 3,)
    assert int(st.num_active) == n and st.spatial_shape == (5, 6, 7)
    np.testing.assert_array_equal(st.to_dense(), x)
    # padding rows: zero features, sentinel coordinate
    assert np.all(np.asarray(st.features[n:]) == 0)
    assert np.all(np.asarray(st.coords[n:]) == np.array([5, 6, 7]))
    # raster order
    keys = (st.coords[:n, 0] * 6 + st.coords[:n, 1]) * 7 + st.coords[:n, 2]
    assert np.all(np.diff(np.asarray(keys)) > 0)


def test_pytree_jit_and_vmap():
    x = random_dense((4, 4, 4), 2, 0.3)
    st = sj.SparseTensor.from_dense(x, 40)
    out = jax.jit(lambda s: s.to_dense())(st)
    np.testing.assert_array_equal(out, x)
    batch = jax.tree.map(lambda *a: jnp.stack(a), st, st)
    assert batch.features.shape == (2, 40, 2)
    np.testing.assert_array_equal(batch.to_dense()[1], x)
    st2 = jax.jit(lambda d: sj.SparseTensor.from_dense(d, 40))(x)
    np.testing.assert_array_equal(st2.coords, st.coords)


def test_from_coords_validation_and_padding():
    coords = np.array([[0, 0, 0], [1, 2, 3]])
    feats = np.ones((2, 4), np.float32)
    st = sj.SparseTensor.from_coords(coords, feats, (4, 4, 4), "1x0e+1x1o", capacity=5)
    assert st.capacity == 5 and int(st.num_active) == 2
    assert st.to_dense()[1, 2, 3, 2] == 1
    with pytest.raises(ValueError, match="outside spatial_shape"):
        sj.SparseTensor.from_coords([[0, 0, 4]], feats[:1], (4, 4, 4))
    with pytest.raises(ValueError, match="duplicate"):
        sj.SparseTensor.from_coords([[0, 0, 1], [0, 0, 1]], feats, (4, 4, 4))
    with pytest.raises(ValueError, match="irreps"):
        sj.SparseTensor.from_coords(coords, feats, (4, 4, 4), "2x0e")
    with pytest.raises(ValueError, match="features: 1 non-finite"):
        sj.SparseTensor.from_coords(coords, np.array([[np.nan, 0, 0, 0], [1, 1, 1, 1]]), (4, 4, 4))
    with pytest.raises(TypeError, match="integer"):
        sj.SparseTensor.from_coords(coords.astype(float), feats, (4, 4, 4))
    with pytest.raises(ValueError, match="capacity"):
        sj.SparseTensor.from_coords(coords, feats, (4, 4, 4), capacity=1)
    # under jit, out-of-grid rows are masked out instead (nothing is written out of the grid)
    f = jax.jit(lambda c: sj.SparseTensor.from_coords(c, feats, (4, 4, 4)).num_active)
    assert int(f(jnp.array([[0, 0, 0], [0, 9, 0]]))) == 1


def test_overflow_is_an_error_outside_jit_and_a_flag_inside():
    x = random_dense((4, 4, 4), 1, 0.5)
    with pytest.raises(sj.CapacityOverflowError, match="capacity"):
        sj.SparseTensor.from_dense(x, 3)
    st = jax.jit(lambda d: sj.SparseTensor.from_dense(d, 3))(x)
    assert bool(st.overflow)
    with pytest.raises(sj.CapacityOverflowError):
        st.check()
    with pytest.raises(ValueError, match="x: "):
        sj.SparseTensor.from_dense(np.full((2, 2, 2, 1), np.inf, np.float32), 8)


def test_empty_tensor_is_valid_and_inert():
    st = sj.SparseTensor.from_dense(np.zeros((4, 4, 4, 1), np.float32), 4)
    assert int(st.num_active) == 0 and not bool(st.overflow)
    k = jnp.ones((3, 3, 3, 1, 1))
    y = sj.sparse_conv(st, k, "dilating", 8)
    assert int(y.num_active) == 0 and np.all(np.asarray(y.features) == 0)
