"""measure_capacities against a brute-force count of occupied voxels on hand-made clouds."""

import itertools

import numpy as np

from ssconv_jax.pipelines.capacity import measure_capacities, round_up


class _Cloud:
    def __init__(self, points):
        self.points = points


def _brute(points, voxel, grid, strides):
    """Occupied cells per level and cells of their 3^3 dilation, by explicit sets."""
    c = points.mean(0)
    cells = set()
    for p in points:
        i = tuple(int(np.floor(v)) for v in (p - c) / voxel + grid / 2)
        if all(0 <= x < grid for x in i):
            cells.add(i)
    levels, dilated = [], []
    for s in strides:
        lv = {tuple(x // s for x in i) for i in cells}
        g = -(-grid // s)
        dl = {tuple(a + d for a, d in zip(u, off, strict=True))
              for u in lv for off in itertools.product((-1, 0, 1), repeat=3)}
        dl = {u for u in dl if all(0 <= x < g for x in u)}
        levels.append(len(lv))
        dilated.append(len(dl))
    return len(cells), levels, dilated


def test_counts_match_a_brute_force_count():
    rng = np.random.default_rng(0)
    # two blobs and a line, some points outside the 8^3 grid (dropped, not counted)
    pts = np.concatenate([rng.normal(0, 0.02, (40, 3)), rng.normal(0.05, 0.01, (30, 3)),
                          np.linspace([-0.1, 0, 0], [0.1, 0, 0], 30)])
    voxel, grid, strides = 0.01, 8, (1, 2, 4)
    base, levels, dilated = _brute(pts, voxel, grid, strides)
    # margin 1, no rotations, every point drawn: the capacities are the counts rounded up to 16
    cap = measure_capacities([_Cloud(pts)], n_points=len(pts), voxel_size=voxel, grid=grid,
                             strides=strides, margin=1.0, rotations=0)
    vol = [(-(-grid // s)) ** 3 for s in strides]
    assert cap["input"] == min(round_up(base), len(pts))
    assert cap["levels"] == tuple(min(round_up(n), v, len(pts)) for n, v in zip(levels, vol, strict=True))
    assert cap["dilate"] == tuple(min(round_up(n), v) for n, v in zip(dilated, vol, strict=True))
    assert cap["steer"] == cap["levels"]
    assert 0 < base < len(pts) and levels[0] == base and levels[-1] < levels[0]


def test_margin_and_rotations_only_grow_the_capacities():
    rng = np.random.default_rng(1)
    clouds = [_Cloud(rng.normal(0, 0.03, (200, 3)) * [1, 0.3, 0.1]) for _ in range(3)]
    kw = dict(n_points=128, voxel_size=0.01, grid=16, strides=(1, 2))
    a = measure_capacities(clouds, margin=1.0, rotations=0, **kw)
    b = measure_capacities(clouds, margin=1.5, rotations=2, **kw)
    assert b["input"] >= a["input"] and all(y >= x for x, y in zip(a["levels"], b["levels"], strict=True))
    assert all(y >= x for x, y in zip(a["dilate"], b["dilate"], strict=True))
    assert round_up(17) == 32 and round_up(16) == 16 and round_up(0.5) == 16
