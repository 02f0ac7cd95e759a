"""Steerable basis kernels (paper Eq. 7-8).

For an input irrep of order l and an output irrep of order k, a basis element is

    kappa^{kl,Jm}(x)_{ab} = phi_m(|x|) sum_j C^{k l J}_{a b j} Y^J_j(x / |x|),
    phi_m(r) = exp(-(r - m)^2 / (2 sigma^2)),

with C = ``e3nn.clebsch_gordan(k, l, J)`` and Y^J e3nn's real spherical harmonics (component
normalisation, l = 1 ordered (x, y, z)). Then kappa(R x) = D^k(R) kappa(x) D^l(R)^T for every
rotation R, with D from ``Irrep.D_from_matrix`` -- the convention used everywhere in this package.

Shells m = 0, 1, ..., (s - 1) // 2 for an s^3 kernel; shell m keeps J <= band_limit[m]
(default 0 for the centre shell, 2m + 1 outside: J <= 3 on shell 1 for s = 3). At |x| = 0 only
J = 0 survives. Under SO(3) (default, as in the paper) every J in |k - l| .. k + l is used;
with ``parity=True`` (O(3)) only those with p_out = p_in (-1)^J.

Normalisation: each element is divided by its Frobenius norm over the s^3 lattice, then scaled
by sqrt((2k + 1) / fan_in), fan_in = the number of (input field, element) pairs feeding one
output field. With weights ~ N(0, 1) an output component then has unit variance when the input
components have unit variance and the whole neighbourhood is active.

Weight order (flat vector of ``num_basis`` entries): output irreps entries, then input irreps
entries, then (u, v, e) in C order for output channel u, input channel v, element e.
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Sequence

import e3nn_jax as e3nn
import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.core.checks import as_irreps

__all__ = [
    "basis_elements",
    "kernel_offsets",
    "num_basis",
    "steerable_basis",
    "steerable_kernel",
]

DEFAULT_SIGMA = 0.6


class Element(NamedTuple):
    """One basis element of an (l_in -> l_out) pair: radial shell m and harmonic order J."""

    shell: int
    J: int


def _check_kernel_size(kernel_size) -> int:
    if not isinstance(kernel_size, (int, np.integer)) or kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be a positive odd int, got {kernel_size!r}")
    return int(kernel_size)


def _band_limits(kernel_size: int, band_limit: Sequence[int] | None) -> tuple[int, ...]:
    n_shells = (kernel_size - 1) // 2 + 1
    if band_limit is None:
        return tuple(0 if m == 0 else 2 * m + 1 for m in range(n_shells))
    band_limit = tuple(int(b) for b in band_limit)
    if len(band_limit) != n_shells:
        raise ValueError(
            f"band_limit needs one J_max per shell ({n_shells} for kernel_size={kernel_size}), "
            f"got {band_limit}"
        )
    return band_limit


@functools.lru_cache(maxsize=None)
def basis_elements(
    ir_in: e3nn.Irrep,
    ir_out: e3nn.Irrep,
    kernel_size: int = 3,
    band_limit: tuple[int, ...] | None = None,
    parity: bool = False,
) -> tuple[Element, ...]:
    """The (shell, J) elements of one irrep pair, in weight order (shell-major)."""
    kernel_size = _check_kernel_size(kernel_size)
    limits = _band_limits(kernel_size, band_limit)
    l, k = ir_in.l, ir_out.l
    out = []
    for m, jmax in enumerate(limits):
        for J in range(abs(k - l), k + l + 1):
            if J > jmax or (m == 0 and J > 0):
                continue
            if parity and ir_out.p != ir_in.p * (-1) ** J:
                continue
            out.append(Element(m, J))
    return tuple(out)


@functools.lru_cache(maxsize=None)
def kernel_offsets(kernel_size: int = 3) -> np.ndarray:
    """Lattice offsets (s^3, 3) int32 in raster order, centred: index - (s - 1) / 2."""
    kernel_size = _check_kernel_size(kernel_size)
    r = np.arange(kernel_size) - (kernel_size - 1) // 2
    return np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3).astype(np.int32)


def _pair_values(xp, points, ir_in, ir_out, elements, sigma, sh):
    """Unnormalised elements at ``points`` (..., 3): (..., n_e, 2k+1, 2l+1)."""
    r = xp.linalg.norm(points, axis=-1)
    at_origin = r < 1e-6
    safe = xp.where(at_origin[..., None], xp.asarray([0.0, 0.0, 1.0], points.dtype), points)
    mats = []
    for m, J in elements:
        y = sh(J, safe)  # (..., 2J+1)
        if J > 0:
            y = xp.where(at_origin[..., None], 0.0, y)
        cg = np.asarray(e3nn.clebsch_gordan(ir_out.l, ir_in.l, J))  # (2k+1, 2l+1, 2J+1)
        phi = xp.exp(-((r - m) ** 2) / (2 * sigma**2))
        mats.append(phi[..., None, None] * xp.einsum("abj,...j->...ab", cg.astype(y.dtype), y))
    return xp.stack(mats, axis=-3)


def _sh_jax(J, x):
    return e3nn.spherical_harmonics(e3nn.Irreps([(1, (J, (-1) ** J))]), x, normalize=True).array


@functools.lru_cache(maxsize=None)
def _lattice_sh(kernel_size: int, lmax: int) -> tuple[np.ndarray, ...]:
    """Y^J at the s^3 lattice offsets for J = 0..lmax, float64 (one e3nn call, cached)."""
    pts = kernel_offsets(kernel_size).astype(np.float64)
    r = np.linalg.norm(pts, axis=-1, keepdims=True)
    safe = np.where(r > 0, pts, np.array([0.0, 0.0, 1.0]))
    irreps = e3nn.Irreps.spherical_harmonics(lmax)
    with jax.enable_x64(True), jax.ensure_compile_time_eval():
        # jit: one compiled call is faster than e3nn's many small eager ops
        sh = jax.jit(lambda x: e3nn.spherical_harmonics(irreps, x, normalize=True).array)
        y = np.asarray(sh(jnp.asarray(safe, jnp.float64)))
    out, start = [], 0
    for J in range(lmax + 1):
        out.append(y[:, start: start + 2 * J + 1])
        start += 2 * J + 1
    return tuple(out)


@functools.lru_cache(maxsize=None)
def _lattice_pair(ir_in, ir_out, kernel_size, band_limit, parity, sigma):
    """Frobenius-normalised elements on the s^3 lattice, float64 numpy (s^3, n_e, 2k+1, 2l+1),
    and the per-element norms used to normalise them."""
    elements = basis_elements(ir_in, ir_out, kernel_size, band_limit, parity)
    if not elements:
        shape = (kernel_size**3, 0, ir_out.dim, ir_in.dim)
        return np.zeros(shape), np.zeros((0,))
    table = _lattice_sh(kernel_size, ir_in.l + ir_out.l)
    pts = kernel_offsets(kernel_size).astype(np.float64)
    vals = _pair_values(np, pts, ir_in, ir_out, elements, sigma, lambda J, x: table[J])
    norms = np.sqrt(np.sum(vals**2, axis=(0, 2, 3)))
    return vals / norms[None, :, None, None], norms


class _Block(NamedTuple):
    """One (output entry i, input entry j) block of the kernel."""

    i: int
    j: int
    mul_out: int
    mul_in: int
    ir_out: e3nn.Irrep
    ir_in: e3nn.Irrep
    n_e: int
    scale: float  # sqrt((2k+1) / fan_in)
    w_start: int  # first weight index


@functools.lru_cache(maxsize=None)
def _blocks(irreps_in, irreps_out, kernel_size, band_limit, parity):
    blocks, w = [], 0
    for i, (mul_o, ir_o) in enumerate(irreps_out):
        fan_in = sum(
            mul_i * len(basis_elements(ir_i, ir_o, kernel_size, band_limit, parity))
            for mul_i, ir_i in irreps_in
        )
        for j, (mul_i, ir_i) in enumerate(irreps_in):
            n_e = len(basis_elements(ir_i, ir_o, kernel_size, band_limit, parity))
            if n_e == 0 or mul_o == 0 or mul_i == 0:
                continue
            scale = float(np.sqrt(ir_o.dim / fan_in))
            blocks.append(_Block(i, j, mul_o, mul_i, ir_o, ir_i, n_e, scale, w))
            w += mul_o * mul_i * n_e
    return tuple(blocks), w


def _normalise_args(irreps_in, irreps_out, kernel_size, band_limit):
    irreps_in = as_irreps(irreps_in, "irreps_in")
    irreps_out = as_irreps(irreps_out, "irreps_out")
    kernel_size = _check_kernel_size(kernel_size)
    band_limit = _band_limits(kernel_size, band_limit)
    return irreps_in, irreps_out, kernel_size, band_limit


def num_basis(irreps_in, irreps_out, kernel_size: int = 3, *, band_limit=None, parity=False) -> int:
    """Number of learnable weights of a steerable kernel irreps_in -> irreps_out."""
    args = _normalise_args(irreps_in, irreps_out, kernel_size, band_limit)
    return _blocks(*args, bool(parity))[1]


def steerable_basis(
    irreps_in,
    irreps_out,
    points,
    kernel_size: int = 3,
    *,
    band_limit=None,
    parity: bool = False,
    sigma: float = DEFAULT_SIGMA,
) -> jax.Array:
    """All basis kernels at arbitrary ``points`` (..., 3) in voxel units.

    Returns (..., n_basis, out_dim, in_dim): element i maps an input feature (in_dim,) to an
    output feature (out_dim,). Memory grows as n_basis * out_dim * in_dim: this is the reference
    form for checks and plots; layers use ``steerable_kernel``, which never builds it.
    """
    irreps_in, irreps_out, kernel_size, band_limit = _normalise_args(
        irreps_in, irreps_out, kernel_size, band_limit
    )
    points = jnp.asarray(points)
    if points.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {points.shape}")
    if not jnp.issubdtype(points.dtype, jnp.floating):
        points = points.astype(jnp.float32)
    return _basis_at(points, irreps_in, irreps_out, kernel_size, band_limit, bool(parity), float(sigma))


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4, 5, 6))
def _basis_at(points, irreps_in, irreps_out, kernel_size, band_limit, parity, sigma):
    blocks, n = _blocks(irreps_in, irreps_out, kernel_size, band_limit, parity)
    batch = points.shape[:-1]
    out = jnp.zeros(batch + (n, irreps_out.dim, irreps_in.dim), points.dtype)
    for b in blocks:
        elements = basis_elements(b.ir_in, b.ir_out, kernel_size, band_limit, parity)
        _, norms = _lattice_pair(b.ir_in, b.ir_out, kernel_size, band_limit, parity, sigma)
        vals = _pair_values(jnp, points, b.ir_in, b.ir_out, elements, sigma, _sh_jax)
        vals = vals * jnp.asarray(b.scale / norms, points.dtype)[:, None, None]  # (..., n_e, k, l)
        eye_o = jnp.eye(b.mul_out, dtype=points.dtype)
        eye_i = jnp.eye(b.mul_in, dtype=points.dtype)
        # (..., u, v, e, u', a, v', c) -> rows (u, v, e), block (u' a, v' c)
        full = jnp.einsum("uU,vV,...eac->...uveUaVc", eye_o, eye_i, vals)
        full = full.reshape(batch + (b.mul_out * b.mul_in * b.n_e, b.mul_out * b.ir_out.dim,
                                     b.mul_in * b.ir_in.dim))
        so, si = irreps_out.slices()[b.i], irreps_in.slices()[b.j]
        out = out.at[..., b.w_start: b.w_start + full.shape[-3], so, si].set(full)
    return out


def steerable_kernel(
    weights,
    irreps_in,
    irreps_out,
    kernel_size: int = 3,
    *,
    band_limit=None,
    parity: bool = False,
    sigma: float = DEFAULT_SIGMA,
) -> jax.Array:
    """Kernel (s, s, s, in_dim, out_dim) (DHWIO) from weights (num_basis,).

    K[a, b, c] = (sum_i weights[i] * B_i(offset)).T with offset = (a, b, c) - (s - 1) / 2 and B
    from ``steerable_basis``; built block by block (never materialises the full basis).
    """
    irreps_in, irreps_out, kernel_size, band_limit = _normalise_args(
        irreps_in, irreps_out, kernel_size, band_limit
    )
    n = _blocks(irreps_in, irreps_out, kernel_size, band_limit, bool(parity))[1]
    weights = jnp.asarray(weights)
    if weights.shape != (n,):
        raise ValueError(
            f"weights must have shape ({n},) for {irreps_in} -> {irreps_out} "
            f"(kernel_size={kernel_size}), got {weights.shape}"
        )
    return _kernel(weights, irreps_in, irreps_out, kernel_size, band_limit, bool(parity),
                   float(sigma))


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4, 5, 6))
def _kernel(weights, irreps_in, irreps_out, kernel_size, band_limit, parity, sigma):
    blocks = _blocks(irreps_in, irreps_out, kernel_size, band_limit, parity)[0]
    dtype = weights.dtype
    s3 = kernel_size**3
    rows = []  # one row of blocks per input entry j, columns = output entries i
    by_pair = {(b.j, b.i): b for b in blocks}
    for j, (mul_i, ir_i) in enumerate(irreps_in):
        cols = []
        for i, (mul_o, ir_o) in enumerate(irreps_out):
            b = by_pair.get((j, i))
            if b is None:
                cols.append(jnp.zeros((s3, mul_i * ir_i.dim, mul_o * ir_o.dim), dtype))
                continue
            basis, _ = _lattice_pair(ir_i, ir_o, kernel_size, band_limit, parity, sigma)
            basis = jnp.asarray(basis * b.scale, dtype)  # (S, e, a, c)
            w = weights[b.w_start: b.w_start + b.mul_out * b.mul_in * b.n_e]
            w = w.reshape(b.mul_out, b.mul_in, b.n_e)
            blk = jnp.einsum("uve,xeac->xvcua", w, basis)
            cols.append(blk.reshape(s3, mul_i * ir_i.dim, mul_o * ir_o.dim))
        rows.append(jnp.concatenate(cols, axis=-1) if cols else None)
    if not rows or irreps_out.dim == 0:
        return jnp.zeros((kernel_size,) * 3 + (irreps_in.dim, irreps_out.dim), dtype)
    kernel = jnp.concatenate(rows, axis=-2)
    return kernel.reshape((kernel_size,) * 3 + (irreps_in.dim, irreps_out.dim))
