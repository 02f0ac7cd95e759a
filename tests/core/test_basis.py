import e3nn_jax as e3nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ssconv_jax as sj
from ssconv_jax.core.basis import basis_elements

LS = ["0e", "1o", "2e", "3o"]

# REFERENCE.md: basis elements per (l_in -> l_out) for s = 3 in the original release
TABLE = {
    (0, 0): 2, (0, 1): 1, (0, 2): 1, (0, 3): 1,
    (1, 0): 1, (1, 1): 4, (1, 2): 3, (1, 3): 2,
    (2, 0): 1, (2, 1): 3, (2, 2): 5, (2, 3): 3,
    (3, 0): 1, (3, 1): 2, (3, 2): 3, (3, 3): 5,
}


def test_num_basis_reproduces_reference_table():
    for (li, lo), n in TABLE.items():
        assert sj.num_basis(LS[li], LS[lo], 3) == n, (li, lo)
    # multiplicities multiply: m_out * m_in * n
    assert sj.num_basis("3x1o", "2x2e", 3) == 3 * 2 * 3
    assert sj.num_basis("4x0e+4x1o+4x2e+4x3o", "4x0e+4x1o+4x2e+4x3o") == 16 * sum(TABLE.values())


def test_parity_option_keeps_only_parity_respecting_harmonics():
    # O(3): 1o -> 1o allows J = 0, 2 (even), not J = 1
    els = basis_elements(e3nn.Irrep("1o"), e3nn.Irrep("1o"), 3, (0, 3), True)
    assert sorted({e.J for e in els}) == [0, 2]
    assert sj.num_basis("1o", "1o", parity=True) < sj.num_basis("1o", "1o")
    assert sj.num_basis("0e", "1e", parity=True) == 0


def test_larger_kernel_has_more_shells():
    assert sj.num_basis("0e", "0e", 5) == 3  # shells 0, 1, 2 each with J = 0
    with pytest.raises(ValueError, match="kernel_size"):
        sj.num_basis("0e", "0e", 4)


IRREPS_IN = "2x0e+1x1o+1x2e+1x3o"
IRREPS_OUT = "1x0e+2x1o+1x2e+1x3o"


def test_basis_equivariant_continuous_rotations_float32():
    # all l_in, l_out <= 3 appear in this pair of mixtures
    err = sj.basis_equivariance_error(IRREPS_IN, IRREPS_OUT, jax.random.PRNGKey(3), n_rotations=6)
    assert err <= 1e-5


@pytest.mark.slow  # ~9 s (x64 compiles anew); the float32 twin above is in the default run
def test_basis_equivariant_continuous_rotations_float64():
    with jax.enable_x64(True):
        key = jax.random.PRNGKey(4)
        kr, kx = jax.random.split(key)
        Rs = e3nn.rand_matrix(kr, (4,), dtype=jnp.float64)
        x = jax.random.normal(kx, (32, 3), dtype=jnp.float64)
        ir_in, ir_out = e3nn.Irreps(IRREPS_IN), e3nn.Irreps(IRREPS_OUT)
        b = sj.steerable_basis(ir_in, ir_out, x)
        assert b.dtype == jnp.float64
        for R in Rs:
            br = sj.steerable_basis(ir_in, ir_out, x @ R.T)
            pred = jnp.einsum("ab,...bc,dc->...ad", ir_out.D_from_matrix(R), b, ir_in.D_from_matrix(R))
            assert float(jnp.max(jnp.abs(br - pred))) <= 1e-10


def test_basis_shape_and_origin():
    n = sj.num_basis(IRREPS_IN, IRREPS_OUT)
    b = sj.steerable_basis(IRREPS_IN, IRREPS_OUT, jnp.zeros((2, 3)))
    assert b.shape == (2, n, e3nn.Irreps(IRREPS_OUT).dim, e3nn.Irreps(IRREPS_IN).dim)
    # at the origin only J = 0 survives: l_in != l_out blocks vanish
    ir_out, ir_in = e3nn.Irreps(IRREPS_OUT), e3nn.Irreps(IRREPS_IN)
    so, si = ir_out.slices()[1], ir_in.slices()[0]  # 1o outputs from 0e inputs
    assert float(jnp.max(jnp.abs(b[:, :, so, si]))) == 0.0
    assert float(jnp.max(jnp.abs(b))) > 0


def test_kernel_matches_basis_contraction_and_lattice_norm():
    n = sj.num_basis(IRREPS_IN, IRREPS_OUT)
    w = jax.random.normal(jax.random.PRNGKey(0), (n,))
    K = sj.steerable_kernel(w, IRREPS_IN, IRREPS_OUT)
    offsets = sj.kernel_offsets(3).astype(np.float32)
    B = sj.steerable_basis(IRREPS_IN, IRREPS_OUT, offsets)
    ref = jnp.einsum("i,xioc->xco", w, B).reshape(K.shape)
    np.testing.assert_allclose(K, ref, atol=1e-6)
    # each element has lattice Frobenius norm sqrt((2l_out+1)/fan_in) > 0
    norms = jnp.sqrt(jnp.sum(B**2, axis=(0, 2, 3)))
    assert float(jnp.min(norms)) > 0


def test_kernel_steerable_on_grid_rotations():
    n = sj.num_basis(IRREPS_IN, IRREPS_OUT)
    w = jax.random.normal(jax.random.PRNGKey(1), (n,))
    K = sj.steerable_kernel(w, IRREPS_IN, IRREPS_OUT).reshape(27, -1, e3nn.Irreps(IRREPS_OUT).dim)
    offsets = sj.kernel_offsets(3)
    index = {tuple(o): i for i, o in enumerate(offsets)}
    ir_in, ir_out = e3nn.Irreps(IRREPS_IN), e3nn.Irreps(IRREPS_OUT)
    for R in sj.grid_rotations()[1:6]:
        Rf = jnp.asarray(R, jnp.float32)
        perm = [index[tuple(R @ o)] for o in offsets]
        # K[x] is (in, out) = kappa(x)^T, so K(Rx) = D_in K(x) D_out^T
        pred = jnp.einsum("ab,xbc,dc->xad", ir_in.D_from_matrix(Rf), K, ir_out.D_from_matrix(Rf))
        np.testing.assert_allclose(K[np.asarray(perm)], pred, atol=2e-5)


def test_bad_arguments_name_themselves():
    with pytest.raises(ValueError, match="irreps_in"):
        sj.num_basis("not irreps", "0e")
    with pytest.raises(ValueError, match="weights"):
        sj.steerable_kernel(jnp.zeros(3), "0e", "0e")
    with pytest.raises(ValueError, match="band_limit"):
        sj.num_basis("0e", "0e", band_limit=(0, 1, 2))


def test_parity_basis_is_o3_equivariant_and_so3_basis_is_not():
    R = e3nn.rand_matrix(jax.random.PRNGKey(5), ())
    M = -R  # an improper rotation (det -1)
    x = jax.random.normal(jax.random.PRNGKey(6), (16, 3))
    ir_in, ir_out = e3nn.Irreps("1x0e+1x1o+1x2e"), e3nn.Irreps("1x0e+1x1o+1x2e")

    def err(parity):
        b = sj.steerable_basis(ir_in, ir_out, x, parity=parity)
        bm = sj.steerable_basis(ir_in, ir_out, x @ M.T, parity=parity)
        pred = jnp.einsum("ab,...bc,dc->...ad", ir_out.D_from_matrix(M), b, ir_in.D_from_matrix(M))
        return float(jnp.max(jnp.abs(bm - pred)))

    assert err(True) < 1e-5
    assert err(False) > 1e-2  # the SO(3) basis (the paper's) ignores parity
