"""Object poses on a view sphere with in-plane rotation, at realistic camera distances."""

from __future__ import annotations

import numpy as np


def look_at_rotation(view_dir: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Model-to-camera rotation (3, 3) of a camera that sees the model origin from ``view_dir``.

    ``view_dir`` (3,) points from the object to the camera, in the model frame. The camera z axis
    (forward) is ``-view_dir``; the image's "up" (-y) follows the model's ``up`` axis when possible.
    """
    v = np.asarray(view_dir, dtype=np.float64)
    v = v / np.linalg.norm(v)
    z = -v
    up = np.asarray(up, dtype=np.float64)
    if abs(np.dot(up, z)) > 0.999:
        up = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)  # image right; y = z x x points down along -up
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])  # rows: camera axes in model coordinates


def rotation_z(angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about z (the camera's optical axis)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def sample_view_dir(rng: np.random.Generator, elevation_deg=(-90.0, 90.0)) -> np.ndarray:
    """(3,) unit direction uniform on the part of the sphere between the elevations (degrees)."""
    lo, hi = np.deg2rad(elevation_deg)
    s = rng.uniform(np.sin(lo), np.sin(hi))
    az = rng.uniform(0.0, 2.0 * np.pi)
    c = np.sqrt(max(0.0, 1.0 - s * s))
    return np.array([c * np.cos(az), c * np.sin(az), s])


def sample_pose(
    rng: np.random.Generator,
    K: np.ndarray,
    width: int,
    height: int,
    radius: float,
    distance=(0.6, 1.2),
    elevation_deg=(-90.0, 90.0),
    inplane_deg=(-180.0, 180.0),
    margin_px: float = 2.0,
):
    """A model-to-camera pose (R (3, 3), t (3,) metres) with the object fully inside the image.

    The viewpoint is uniform on the view sphere (between the elevations), the in-plane rotation
    uniform in ``inplane_deg``, the distance of the object centre uniform in ``distance`` and its
    image position uniform among the positions where its bounding sphere (``radius``) fits.
    """
    R = rotation_z(np.deg2rad(rng.uniform(*inplane_deg))) @ look_at_rotation(
        sample_view_dir(rng, elevation_deg)
    )
    z = rng.uniform(*distance)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # projected radius of the bounding sphere, with 15 % slack for the off-axis stretch
    rx = 1.15 * fx * radius / (z - radius) + margin_px
    ry = 1.15 * fy * radius / (z - radius) + margin_px
    u_lo, u_hi = rx, width - 1 - rx
    v_lo, v_hi = ry, height - 1 - ry
    u = rng.uniform(u_lo, u_hi) if u_hi > u_lo else cx
    v = rng.uniform(v_lo, v_hi) if v_hi > v_lo else cy
    t = z * np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
    return R, t


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) rotation uniform on SO(3) (from a random unit quaternion)."""
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
