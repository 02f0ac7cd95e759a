"""Rigid registration of an observed cloud to an object model: the weighted least-squares rigid
fit (Kabsch) and trimmed point-to-point ICP that refines a pose estimate.

A network's pose is a vote over a few hundred noisy points; ICP then aligns the model to the
observed surface itself, which fixes the small rotation and centimetre-level translation errors
that the votes leave (it cannot fix a wrong basin: a flipped or 40-degree-off estimate stays
wrong). Each observed point is matched to its nearest model point, so a partial view (only
the visible side observed) is fitted to the part of the model it shows. Trimming drops the
worst-matched fraction at every iteration: background pixels at mask edges, flying depth
pixels and occluder points inside a predicted mask are not pulled onto the model.

All functions are pure jnp, broadcast over leading batch axes and jit/vmap-safe (static
iteration count, brute-force nearest neighbours: (N, M) distances per sample, fine for the
pose networks' N ~ 10^2-10^3 observed and M ~ 10^3 model points). Poses map model points
to the camera: p = R m + t.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["ICP_METRICS", "cloud_normals", "icp_refine", "rigid_fit"]

#: "point": point-to-point (a Kabsch fit per iteration; the default); "plane": point-to-plane
#: (the distance along the observed surface's normal, which :func:`cloud_normals` estimates
#: from each point's nearest neighbours, so it is only as good as the cloud is dense and clean).
ICP_METRICS = ("plane", "point")


def rigid_fit(src, dst, weights):
    """Rotation R (..., 3, 3) and translation t (..., 3) minimising
    sum_i w_i |R src_i + t - dst_i|^2 (Kabsch with weights; a proper rotation, det +1).

    src, dst: (..., N, 3); weights: (..., N) >= 0. Where fewer than 3 points carry weight the
    fit is undetermined: R = identity and t = the weighted mean offset (0 without any weight).
    """
    src, dst = jnp.asarray(src), jnp.asarray(dst)
    w = jnp.asarray(weights, src.dtype)
    wsum = jnp.sum(w, -1, keepdims=True)
    safe = jnp.maximum(wsum, 1e-12)
    cs = jnp.sum(w[..., None] * src, -2) / safe
    cd = jnp.sum(w[..., None] * dst, -2) / safe
    H = jnp.einsum("...n,...ni,...nj->...ij", w, src - cs[..., None, :], dst - cd[..., None, :])
    U, _, Vt = jnp.linalg.svd(H)
    # reflection guard: flip the axis of the smallest singular value when det(V U^T) < 0
    d = jnp.sign(jnp.linalg.det(jnp.swapaxes(Vt, -1, -2) @ jnp.swapaxes(U, -1, -2)))
    D = jnp.concatenate([jnp.ones(d.shape + (2,), src.dtype), jnp.where(d == 0, 1.0, d)[..., None]], -1)
    R = jnp.swapaxes(Vt, -1, -2) @ (D[..., :, None] * jnp.swapaxes(U, -1, -2))
    enough = jnp.sum(w > 0, -1) >= 3
    R = jnp.where(enough[..., None, None], R, jnp.eye(3, dtype=src.dtype))
    t = cd - jnp.einsum("...ij,...j->...i", R, cs)
    return R, t


def _nearest(q, model, model_valid):
    """Index (..., N) of each query's nearest valid model point and its squared distance.

    The (N, M) squared distances are summed per coordinate (XLA fuses that into one pass; an
    expanded |q|^2 - 2 q.m + |m|^2 with its K = 3 matmul was 15x slower on CPU), and the
    arg-min is a plain min over int32 keys: the bits of a non-negative float32 sort like the
    float, so the low ceil(log2 M) mantissa bits are replaced by the column index (a relative
    resolution of 2^-(23 - log2 M): ties closer than that are broken by index). XLA:CPU's
    variadic arg-min reduction was 3x slower than the whole distance pass.
    """
    m = model.shape[-2]
    d2 = sum((q[..., :, None, i] - model[..., None, :, i]) ** 2 for i in range(3))
    bits = max(1, (m - 1).bit_length())
    if bits <= 12:
        d2 = jnp.where(model_valid[..., None, :], d2, jnp.float32(3e38))
        key = jax.lax.bitcast_convert_type(d2.astype(jnp.float32), jnp.int32)
        key = (key & ~((1 << bits) - 1)) | jnp.arange(m, dtype=jnp.int32)
        j = jnp.min(key, -1) & ((1 << bits) - 1)
    else:  # too many model points for the packed key's resolution
        j = jnp.argmin(jnp.where(model_valid[..., None, :], d2, jnp.inf), -1)
    src = jnp.take_along_axis(model, j[..., None], -2)
    return j, src, jnp.sum((q - src) ** 2, -1)


def _trim_threshold(d2, valid, keep: float):
    """Per sample, the squared distance below which the best ``keep`` fraction of the valid
    matches lie (inf when ``keep`` >= 1)."""
    if keep >= 1.0:
        return jnp.full(d2.shape[:-1], jnp.inf, d2.dtype)
    srt = jnp.sort(jnp.where(valid, d2, jnp.inf), -1)
    n = jnp.sum(valid, -1)
    k = jnp.clip(jnp.ceil(keep * n).astype(jnp.int32) - 1, 0, d2.shape[-1] - 1)
    return jnp.take_along_axis(srt, k[..., None], -1)[..., 0]


def cloud_normals(points, valid, k: int = 10):
    """Unit normals (..., N, 3) of a cloud (..., N, 3): the least-variance axis of each point's
    ``k`` nearest valid neighbours (itself included); the sign is arbitrary."""
    d2 = jnp.sum((points[..., :, None, :] - points[..., None, :, :]) ** 2, -1)
    d2 = jnp.where(valid[..., None, :], d2, jnp.inf)
    _, nb = jax.lax.top_k(-d2, min(k, points.shape[-2]))
    nbv = jnp.take_along_axis(valid[..., None, :], nb, -1)
    q = jnp.take_along_axis(points[..., None, :, :], nb[..., None], -2)  # (..., N, k, 3)
    w = nbv.astype(points.dtype)[..., None]
    mu = jnp.sum(w * q, -2) / jnp.maximum(jnp.sum(w, -2), 1.0)
    c = q - mu[..., None, :]
    cov = jnp.einsum("...ki,...kj->...ij", w * c, c)
    _, vecs = jnp.linalg.eigh(cov)
    return vecs[..., 0]


def _plane_step(src, dst, normals, w):
    """Small-motion point-to-plane update: the (omega, tau) minimising
    sum_i w_i ((src_i + omega x src_i + tau - dst_i) . n_i)^2 as (dR (..., 3, 3), tau (..., 3))
    with dR the rotation of the vector omega (Rodrigues)."""
    a = jnp.cross(src, normals)  # d/d omega of (omega x s) . n
    J = jnp.concatenate([a, normals], -1)  # (..., N, 6)
    r = jnp.sum((dst - src) * normals, -1)
    wf = jnp.asarray(w, src.dtype)
    A = jnp.einsum("...n,...ni,...nj->...ij", wf, J, J)
    # damping: directions the surface does not constrain (the in-plane motions of a flat patch,
    # the spin of a cylinder) stay put instead of solving a singular system
    lam = 1e-4 * jnp.trace(A, axis1=-2, axis2=-1)[..., None, None] / 6 + 1e-12
    x = jnp.linalg.solve(A + lam * jnp.eye(6, dtype=src.dtype),
                         jnp.einsum("...n,...ni,...n->...i", wf, J, r)[..., None])[..., 0]
    x = jnp.where(jnp.all(jnp.isfinite(x), -1, keepdims=True), x, 0.0)
    omega, tau = x[..., :3], x[..., 3:]
    theta = jnp.sqrt(jnp.sum(omega * omega, -1) + 1e-24)[..., None, None]
    kx = omega / theta[..., 0]
    K = jnp.zeros(omega.shape[:-1] + (3, 3), src.dtype)
    K = K.at[..., 0, 1].set(-kx[..., 2]).at[..., 0, 2].set(kx[..., 1]).at[..., 1, 0].set(kx[..., 2])
    K = K.at[..., 1, 2].set(-kx[..., 0]).at[..., 2, 0].set(-kx[..., 1]).at[..., 2, 1].set(kx[..., 0])
    dR = jnp.eye(3, dtype=src.dtype) + jnp.sin(theta) * K + (1 - jnp.cos(theta)) * (K @ K)
    return dR, tau


def icp_refine(points, valid, model, model_valid, R, t, iters: int = 30, keep: float = 0.9,
               metric: str = "point", max_rotation_deg: float | None = None):
    """Refine poses (R, t) by trimmed ICP of the observed points onto the model.

    Args:
      points: (..., N, 3) observed cloud (camera frame, metres); valid: (..., N) bool.
      model: (..., M, 3) model points (object frame, metres); model_valid: (..., M) bool.
      R: (..., 3, 3), t: (..., 3): the initial poses (model -> camera).
      iters: ICP iterations (static).
      keep: fraction of each cloud's valid points kept at every iteration (the best-matched
        ones), in (0, 1]; 1 = plain ICP.
      metric: "plane" (point-to-plane, normals of the observed cloud by :func:`cloud_normals`)
        or "point" (point-to-point); see :data:`ICP_METRICS`.
      max_rotation_deg: a refinement that turns the pose by more than this is undone (the
        initial pose is returned): ICP is a local method, and a large turn means it slid along
        the surface into another basin (a box's faces, a cylinder's side), not that it fixed a
        large error. None: no limit.

    Returns (R, t, rms, accepted): the refined poses, the root-mean-square distance (metres)
    of the kept matches at the returned pose (...,), and whether the refinement was kept
    (...,) bool. A sample without valid points keeps its pose (rms 0).
    """
    if not 0.0 < keep <= 1.0:
        raise ValueError(f"keep: must be in (0, 1], got {keep}")
    if iters < 0:
        raise ValueError(f"iters: must be >= 0, got {iters}")
    if metric not in ICP_METRICS:
        raise ValueError(f"metric: expected one of {ICP_METRICS}, got {metric!r}")
    points = jnp.asarray(points, jnp.float32)
    model = jnp.asarray(model, jnp.float32)
    valid = jnp.asarray(valid, bool)
    model_valid = jnp.asarray(model_valid, bool)
    usable = jnp.any(valid, -1) & jnp.any(model_valid, -1)
    normals = cloud_normals(points, valid) if metric == "plane" else None

    def matches(R, t):
        q = jnp.einsum("...ni,...ij->...nj", points - t[..., None, :], R)  # R^T (p - t)
        _, src, d2 = _nearest(q, model, model_valid)
        w = valid & (d2 <= _trim_threshold(d2, valid, keep)[..., None])
        return src, w, d2

    def step(_, pose):
        R0, t0 = pose
        src, w, _ = matches(R0, t0)
        if metric == "point":
            R1, t1 = rigid_fit(src, points, w)
        else:  # linearised about the current pose, rotating about the observed centroid c
            c = jnp.sum(w[..., None] * points, -2) / jnp.maximum(jnp.sum(w, -1), 1)[..., None]
            moved = jnp.einsum("...ij,...nj->...ni", R0, src) + (t0 - c)[..., None, :]
            dR, tau = _plane_step(moved, points - c[..., None, :], normals, w)
            R1, t1 = dR @ R0, jnp.einsum("...ij,...j->...i", dR, t0 - c) + c + tau
        ok = usable & (jnp.sum(w, -1) >= 3)
        return (jnp.where(ok[..., None, None], R1, R0), jnp.where(ok[..., None], t1, t0))

    R0, t0 = jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32)
    R, t = jax.lax.fori_loop(0, iters, step, (R0, t0))
    accepted = usable
    if max_rotation_deg is not None:
        cos = (jnp.trace(jnp.swapaxes(R0, -1, -2) @ R, axis1=-2, axis2=-1) - 1) / 2
        accepted = accepted & (cos >= jnp.cos(jnp.deg2rad(max_rotation_deg)))
    R = jnp.where(accepted[..., None, None], R, R0)
    t = jnp.where(accepted[..., None], t, t0)
    _, w, d2 = matches(R, t)
    rms = jnp.sqrt(jnp.sum(jnp.where(w, d2, 0.0), -1) / jnp.maximum(jnp.sum(w, -1), 1))
    return R, t, rms, accepted
