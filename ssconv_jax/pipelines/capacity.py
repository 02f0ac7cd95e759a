"""Static row capacities of a pose network, measured on data (numpy, host side).

Padded rows cost as much as real ones, so the capacity of every level should be close to the
largest occupancy the data produces, with a margin; the network's overflow flag catches the
rare cloud that needs more (training and evaluation then stop with a clear error).
"""

from __future__ import annotations

import numpy as np

from ssconv_jax.core.keys import in_grid
from ssconv_jax.data.batching import choose_indices

__all__ = ["measure_capacities", "round_up"]

_NEIGHBOURS = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)


def round_up(x: float, multiple: int = 16) -> int:
    return int(-(-int(np.ceil(x)) // multiple) * multiple)


def _occupancy(points, voxel_size, grid, strides):
    c = points.mean(0)
    idx = np.floor((points - c) / voxel_size + grid / 2).astype(np.int64)
    idx = idx[in_grid(idx, (grid,) * 3)]
    base = len(np.unique(idx, axis=0))
    levels, dilated = [], []
    for s in strides:
        u = np.unique(idx // s, axis=0)
        levels.append(len(u))
        d = (u[:, None, :] + _NEIGHBOURS[None]).reshape(-1, 3)
        g = -(-grid // s)
        d = d[in_grid(d, (g,) * 3)]
        dilated.append(len(np.unique(d, axis=0)))
    return base, levels, dilated


def measure_capacities(samples, n_points: int, voxel_size: float, grid: int, strides,
                       margin: float = 1.25, max_samples: int = 400, seed: int = 0,
                       rotations: int = 2) -> dict:
    """Capacities for clouds of ``n_points`` points drawn from ``samples`` (ObjectSample list).

    Each sampled cloud is also measured under ``rotations`` random rotations about its centroid
    (Feature-Steering re-voxelises rotated clouds). Returns {"input", "levels", "steer",
    "dilate"}: the max occupancy times ``margin``, rounded up to 16, capped by the grid volume
    and (for row counts of a voxelised cloud) by ``n_points``.
    """
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(samples), size=min(len(samples), max_samples), replace=False)
    base_max, lv_max, dl_max = 0, np.zeros(len(strides)), np.zeros(len(strides))
    for i in pick:
        pts = np.asarray(samples[int(i)].points, np.float64)
        idx, n_valid = choose_indices(len(pts), n_points, rng)
        pts = pts[idx[:n_valid]]
        for r in range(rotations + 1):
            p = pts
            if r:
                q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
                p = (pts - pts.mean(0)) @ q.T + pts.mean(0)
            b, lv, dl = _occupancy(p, voxel_size, grid, strides)
            base_max = max(base_max, b)
            lv_max = np.maximum(lv_max, lv)
            dl_max = np.maximum(dl_max, dl)
    vol = [(-(-grid // s)) ** 3 for s in strides]
    levels = tuple(min(round_up(m * margin), v, n_points) for m, v in zip(lv_max, vol, strict=True))
    dilate = tuple(min(round_up(m * margin), v) for m, v in zip(dl_max, vol, strict=True))
    return {"input": min(round_up(base_max * margin), n_points), "levels": levels,
            "steer": levels, "dilate": dilate}
