"""Fixed-size sampling and batching."""

import numpy as np
import pytest

from ssconv_jax.data.batching import BATCH_KEYS, BatchIterator, choose_indices, make_example
from ssconv_jax.data.sample import ObjectSample


def _sample(n, obj_id=1, m=50):
    rng = np.random.default_rng(n)
    pts = rng.normal(size=(n, 3)).astype(np.float32)
    return ObjectSample(
        points=pts, rgb=rng.random((n, 3), dtype=np.float32), pixels=np.zeros((n, 2), np.int32),
        R=np.eye(3, dtype=np.float32), t=np.array([0, 0, n], np.float32), obj_id=obj_id,
        model_points=rng.normal(size=(m, 3)).astype(np.float32), diameter=0.1 * obj_id,
        symmetric=obj_id == 2, scene_id=obj_id, im_id=n, gt_id=0,
        K=np.eye(3, dtype=np.float32))


def test_choose_indices():
    rng = np.random.default_rng(0)
    idx, nv = choose_indices(100, 30, rng)
    assert nv == 30 and len(np.unique(idx)) == 30 and idx.max() < 100
    idx, nv = choose_indices(10, 30, rng)
    assert nv == 10 and len(idx) == 30
    assert sorted(idx[:10]) == list(range(10))  # every point once, first
    with pytest.raises(ValueError, match="empty"):
        choose_indices(0, 5, rng)


def test_make_example_shapes():
    ex = make_example(_sample(300), np.random.default_rng(0), n_points=128, n_model_points=40)
    assert ex["points"].shape == (128, 3) and ex["points"].dtype == np.float32
    assert ex["model_points"].shape == (40, 3)
    assert ex["n_valid"] == 128
    ex = make_example(_sample(20), np.random.default_rng(0), n_points=128, n_model_points=100)
    assert ex["n_valid"] == 20
    assert len(np.unique(ex["points"][:20], axis=0)) == 20
    # every row is an observed point
    src = {tuple(p) for p in _sample(20).points}
    assert all(tuple(p) in src for p in ex["points"])


def test_batches_fixed_shape_and_deterministic():
    samples = [_sample(n, obj_id=1 + n % 3) for n in (5, 50, 500, 7, 64, 80, 90)]
    it = BatchIterator(samples, batch_size=3, n_points=64, n_model_points=16, seed=4)
    assert len(it) == 2
    batches = list(it.epoch(0))
    assert len(batches) == 2
    for b in batches:
        assert set(b) == set(BATCH_KEYS)
        assert b["points"].shape == (3, 64, 3) and b["rgb"].shape == (3, 64, 3)
        assert b["R"].shape == (3, 3, 3) and b["t"].shape == (3, 3)
        assert b["model_points"].shape == (3, 16, 3)
        for k in ("obj_id", "diameter", "symmetric", "n_valid"):
            assert b[k].shape == (3,)
        assert b["symmetric"].dtype == bool
        np.testing.assert_array_equal(b["symmetric"], b["obj_id"] == 2)
        np.testing.assert_array_equal(b["n_valid"], np.minimum(b["im_id"], 64))
    np.random.seed(123)  # the global state must not matter
    again = list(BatchIterator(samples, 3, 64, 16, seed=4).epoch(0))
    for a, b in zip(batches, again, strict=True):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
    other = list(it.epoch(1))
    assert not all(np.array_equal(a["im_id"], b["im_id"]) for a, b in zip(batches, other, strict=True))


def test_pad_last_batch_and_iteration():
    samples = [_sample(n) for n in (10, 20, 30, 40, 50)]
    it = BatchIterator(samples, batch_size=2, n_points=8, n_model_points=4, shuffle=False,
                       drop_last=False)
    batches = list(it.epoch(0))
    assert len(it) == len(batches) == 3
    assert batches[-1]["valid"].tolist() == [True, False]
    assert batches[-1]["points"].shape == (2, 8, 3)
    seen = np.concatenate([b["im_id"][b["valid"]] for b in batches])
    assert seen.tolist() == [10, 20, 30, 40, 50]
    stream = iter(BatchIterator(samples, batch_size=2, n_points=8, n_model_points=4))
    assert len([next(stream) for _ in range(7)]) == 7  # runs across epochs


def test_bad_arguments():
    with pytest.raises(ValueError, match="batch_size"):
        BatchIterator([_sample(5)], batch_size=2)
    with pytest.raises(ValueError, match="samples"):
        BatchIterator([], batch_size=1)
