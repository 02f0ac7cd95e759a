"""First-hit ray casting of posed triangle meshes through pinhole pixel centres.

Two interchangeable backends return, for every pixel of a region, the depth (camera z, metres)
of the first surface hit by the ray through that pixel's centre and the index of the hit face:

* ``"numpy"`` (always available): exact ray/triangle intersection for the pixel-centre rays,
  with the candidate rays of each triangle found in screen space (the pixel centres inside the
  triangle's projected bounding box) instead of a BVH. With the camera at the origin the
  Moller-Trumbore terms of a triangle are affine in the ray direction (a, b, 1), so each
  (triangle, pixel) candidate costs a few multiply-adds; a per-pixel minimum keeps the first hit.
* ``"embree"`` (when ``embreex`` is importable): trimesh's Embree intersector, built once per
  mesh in the model frame; rays are moved into the model frame instead of moving the mesh.

``"auto"`` picks numpy: both backends give the same first hits (to ~1e-15 m), and at object-sized
footprints the numpy caster measured as fast as Embree here (benchmarks/synth_speed.py), so
datasets do not depend on whether embreex happens to be installed. trimesh's own pure-Python
intersector (``trimesh.ray.ray_triangle``) needs ``rtree``, which is not a dependency.

Pixel convention (OpenCV): the centre of column ``u``, row ``v`` is at image coordinates (u, v); the
ray through it has camera direction ((u - cx) / fx, (v - cy) / fy, 1).
"""

from __future__ import annotations

import numpy as np
import trimesh

try:  # optional speed-up
    from trimesh.ray.ray_pyembree import RayMeshIntersector as _EmbreeIntersector

    HAS_EMBREE = True
except ImportError:  # pragma: no cover - depends on the environment
    _EmbreeIntersector = None
    HAS_EMBREE = False

#: Near plane, metres: triangles with a vertex closer than this are not drawn.
NEAR = 1e-3
#: Candidate (triangle, pixel) pairs processed at once by the numpy backend.
_CHUNK = 1 << 21


def resolve_backend(backend: str) -> str:
    """Map ``"auto"`` to a concrete backend and check that the requested one exists."""
    if backend == "auto":
        return "numpy"
    if backend == "embree" and not HAS_EMBREE:
        raise ValueError("backend: 'embree' requested but embreex is not installed")
    if backend not in ("numpy", "embree"):
        raise ValueError(f"backend: expected 'auto', 'numpy' or 'embree', got {backend!r}")
    return backend


def project_box(vertices_cam: np.ndarray, K: np.ndarray, width: int, height: int):
    """Pixel region (x0, y0, x1, y1), half-open and clipped to the image, that contains the
    projection of points ``vertices_cam`` (N, 3) metres; None when empty or behind the camera."""
    z = vertices_cam[:, 2]
    if np.any(z <= NEAR):
        return None
    u = K[0, 0] * vertices_cam[:, 0] / z + K[0, 2]
    v = K[1, 1] * vertices_cam[:, 1] / z + K[1, 2]
    x0, x1 = max(int(np.ceil(u.min())), 0), min(int(np.floor(u.max())) + 1, width)
    y0, y1 = max(int(np.ceil(v.min())), 0), min(int(np.floor(v.max())) + 1, height)
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, y0, x1, y1


def cast_numpy(
    vertices_cam: np.ndarray,
    faces: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    cull_backfaces: bool = True,
):
    """First hits of all pixel-centre rays of a ``width`` x ``height`` image against a mesh.

    Args:
        vertices_cam: (V, 3) float vertices in the camera frame, metres.
        faces: (F, 3) int faces (counter-clockwise seen from outside).
        K: (3, 3) intrinsics.
        cull_backfaces: skip faces turned away from the camera (valid for closed meshes seen from
            outside, which is all this library renders).

    Returns:
        (roi, depth, face): roi = (x0, y0, x1, y1) or None when nothing is hit; depth (h, w)
        float64 camera z of the first hit (inf where none); face (h, w) int32 (-1 where none).
    """
    v = np.asarray(vertices_cam, dtype=np.float64)
    f = np.asarray(faces)
    tri = v[f]  # (F, 3, 3)
    keep = (tri[:, :, 2] > NEAR).all(axis=1)
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    n = np.cross(e1, e2)
    if cull_backfaces:
        keep &= np.einsum("ij,ij->i", n, tri[:, 0]) < 0.0
    idx = np.nonzero(keep)[0]
    if len(idx) == 0:
        return None, None, None
    tri, e1, e2, n = tri[idx], e1[idx], e2[idx], n[idx]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u = fx * tri[:, :, 0] / tri[:, :, 2] + cx
    w = fy * tri[:, :, 1] / tri[:, :, 2] + cy
    u0 = np.maximum(np.ceil(u.min(axis=1)), 0).astype(np.int64)
    u1 = np.minimum(np.floor(u.max(axis=1)), width - 1).astype(np.int64)
    v0 = np.maximum(np.ceil(w.min(axis=1)), 0).astype(np.int64)
    v1 = np.minimum(np.floor(w.max(axis=1)), height - 1).astype(np.int64)
    nu = np.maximum(u1 - u0 + 1, 0)
    nv = np.maximum(v1 - v0 + 1, 0)
    count = nu * nv
    has = count > 0
    if not has.any():
        return None, None, None
    idx, tri, e1, e2, n = idx[has], tri[has], e1[has], e2[has], n[has]
    u0, v0, nu, count = u0[has], v0[has], nu[has], count[has]
    x0, x1 = int(u0.min()), int((u0 + nu).max())
    y0 = int(v0.min())
    y1 = int((v0 + count // nu).max())
    rw, rh = x1 - x0, y1 - y0
    # Moller-Trumbore with the origin at 0 and direction d = (a, b, 1): every term is d . X for
    # a per-triangle vector X, i.e. affine in (a, b).
    p0 = tri[:, 0]
    det_vec = -n  # det = e1 . (d x e2) = -d . n
    bu_vec = np.cross(p0, e2)  # (-p0) . (d x e2) = d . (p0 x e2)
    bv_vec = np.cross(e1, p0)  # d . ((-p0) x e1) = d . (e1 x p0)
    t_num = np.einsum("ij,ij->i", p0, n)  # t = (p0 . n) / (d . n)

    zbuf = np.full(rh * rw, np.inf)
    fbuf = np.full(rh * rw, -1, dtype=np.int32)
    starts = np.concatenate([[0], np.cumsum(count)])
    t_start = 0
    while t_start < len(count):
        # a chunk of triangles whose candidate pairs fit in _CHUNK
        t_end = int(np.searchsorted(starts, starts[t_start] + _CHUNK, side="right")) - 1
        t_end = min(max(t_end, t_start + 1), len(count))
        sl = slice(t_start, t_end)
        c = count[sl]
        pair_tri = np.repeat(np.arange(t_start, t_end), c)
        local = np.arange(int(c.sum())) - np.repeat(starts[sl] - starts[t_start], c)
        pu = u0[pair_tri] + local % nu[pair_tri]
        pv = v0[pair_tri] + local // nu[pair_tri]
        a = (pu - cx) / fx
        b = (pv - cy) / fy

        def dot(vec, pt=pair_tri, a=a, b=b):
            return a * vec[pt, 0] + b * vec[pt, 1] + vec[pt, 2]

        det = dot(det_vec)
        ok = np.abs(det) > 1e-18
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        bu = dot(bu_vec) * inv
        bv = dot(bv_vec) * inv
        z = -t_num[pair_tri] * inv  # t = (p0.n)/(d.n) = -(p0.n)/det
        ok &= (bu >= 0.0) & (bv >= 0.0) & (bu + bv <= 1.0) & (z > NEAR)
        pix = (pv[ok] - y0) * rw + (pu[ok] - x0)
        z = z[ok]
        hit_tri = pair_tri[ok]
        np.minimum.at(zbuf, pix, z)
        win = z <= zbuf[pix]
        fbuf[pix[win]] = idx[hit_tri[win]]
        t_start = t_end
    hit = fbuf >= 0
    if not hit.any():
        return None, None, None
    return (x0, y0, x1, y1), zbuf.reshape(rh, rw), fbuf.reshape(rh, rw)


def pixel_rays(roi, K: np.ndarray) -> np.ndarray:
    """(h * w, 3) camera ray directions (a, b, 1) of the pixel centres of ``roi``, row-major."""
    x0, y0, x1, y1 = roi
    vv, uu = np.mgrid[y0:y1, x0:x1]
    d = np.stack(
        [(uu.ravel() - K[0, 2]) / K[0, 0], (vv.ravel() - K[1, 2]) / K[1, 1], np.ones(uu.size)],
        axis=1,
    )
    return d


class EmbreeMesh:
    """An Embree intersector of one mesh in its own (model) frame, reused for every pose."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        if not HAS_EMBREE:
            raise ValueError("backend: embreex is not installed")

        mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
        self._vertices = np.asarray(vertices, dtype=np.float64)
        self._intersector = _EmbreeIntersector(mesh, scale_to_box=True)

    def cast(self, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int):
        """Same outputs as :func:`cast_numpy` for the mesh posed as ``R x + t``."""
        R = np.asarray(R, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64)
        corners = self._vertices @ R.T + t
        roi = project_box(corners, K, width, height)
        if roi is None:
            return None, None, None
        x0, y0, x1, y1 = roi
        d_cam = pixel_rays(roi, K)
        origin = -R.T @ t
        d_model = d_cam @ R  # R^T d for each row
        origins = np.broadcast_to(origin, d_model.shape)
        loc, ray_idx, tri_idx = self._intersector.intersects_location(
            origins, d_model, multiple_hits=False
        )
        n = (y1 - y0) * (x1 - x0)
        zbuf = np.full(n, np.inf)
        fbuf = np.full(n, -1, dtype=np.int32)
        if len(ray_idx):
            z = loc @ R[2] + t[2]
            good = z > NEAR
            zbuf[ray_idx[good]] = z[good]
            fbuf[ray_idx[good]] = tri_idx[good]
        if not (fbuf >= 0).any():
            return None, None, None
        return roi, zbuf.reshape(y1 - y0, x1 - x0), fbuf.reshape(y1 - y0, x1 - x0)
