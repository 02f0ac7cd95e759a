"""The shared task scaffold: split, object vocabulary, collation, step batches, capacity and size
fill-in, the predictor's overflow check."""

import dataclasses

import numpy as np
import pytest

from ssconv_jax.core.checks import CapacityOverflowError
from ssconv_jax.models.configs import CategoryPoseConfig, EncoderConfig
from ssconv_jax.pipelines.scaffold import (
    StepBatches,
    check_overflow,
    checked_predictor,
    collate_examples,
    fill_capacities,
    fill_size_priors,
    object_index,
    objects_of,
    split_train_val,
)
from tests.pose_helpers import TINY_SPEC, tiny_config


@dataclasses.dataclass
class _S:
    obj_id: int
    points: np.ndarray


def _samples(n=12, seed=0):
    rng = np.random.default_rng(seed)
    return [_S(int(o), rng.normal(0, 0.03, (50, 3)).astype(np.float32) + [0, 0, 0.7])
            for o in rng.choice([3, 7], n)]


def test_split_is_seeded_disjoint_and_keeps_order():
    s = list(range(20))
    tr, va = split_train_val(s, 0.25, seed=1)
    assert len(va) == 5 and sorted(tr + va) == s and tr == sorted(tr) and va == sorted(va)
    assert split_train_val(s, 0.25, seed=1) == (tr, va) and split_train_val(s, 0.25, seed=2) != (tr, va)
    assert split_train_val(s[:9], 0.5, 0) == (s[:9], [])  # too few to hold out
    assert split_train_val(s, 0.0, 0) == (s, [])


def test_objects_of_and_object_index():
    samples = _samples()
    ids, kept = objects_of(samples)
    assert ids == (3, 7) and len(kept) == len(samples)
    ids, kept = objects_of(samples, (7,))
    assert ids == (7,) and {s.obj_id for s in kept} == {7}
    with pytest.raises(ValueError, match=r"objects: \[99\]"):
        objects_of(samples, (7, 99))
    np.testing.assert_array_equal(object_index([[7, 3], [3, 3]], (3, 7)), [[1, 0], [0, 0]])
    with pytest.raises(ValueError, match="obj_id: objects \\[5\\]"):
        object_index([5], (3, 7))


def test_collate_and_step_batches_are_pure_functions_of_the_step():
    samples = _samples()

    def example(s, rng):
        idx = rng.choice(len(s.points), 16)
        return {"points": s.points[idx], "obj_id": np.int32(s.obj_id)}

    b = StepBatches(samples, (3, 7), 4, example, seed=5)
    assert b.steps_per_epoch == 3
    x, y = b(4), b(4)
    for k in x:
        np.testing.assert_array_equal(x[k], y[k])
    assert x["points"].shape == (4, 16, 3) and x["valid_points"].all()
    np.testing.assert_array_equal(x["obj_index"], object_index(x["obj_id"], (3, 7)))
    assert not np.array_equal(b(4)["points"], b(5)["points"])
    with pytest.raises(ValueError, match="batch_size"):
        StepBatches(samples[:3], (3, 7), 4, example)
    with pytest.raises(ValueError, match="examples"):
        collate_examples([], (3,))


def test_fill_capacities_measures_only_what_is_missing():
    samples = _samples()
    cfg = tiny_config(n_points=48, voxel_size=0.01)
    full = fill_capacities(cfg, samples)
    enc, st = full.encoder, full.steering
    assert enc.input_capacity and len(enc.level_capacities) == len(TINY_SPEC.stages)
    assert all(c % 16 == 0 for c in enc.level_capacities + st.dilate_capacities)
    given = dataclasses.replace(cfg, encoder=dataclasses.replace(cfg.encoder, level_capacities=(48, 32, 16)))
    assert fill_capacities(given, samples).encoder.level_capacities == (48, 32, 16)
    assert fill_capacities(full, []) is full  # nothing to measure
    # the category net's steering levels are measured on clouds divided by the size prior
    cat = CategoryPoseConfig(object_ids=(3, 7), size_ref=((0.1, 0.1, 0.1), (0.2, 0.2, 0.2)),
                             encoder=EncoderConfig(backbone=TINY_SPEC, n_points=48, grid=16, voxel_size=0.01))
    c = fill_capacities(cat, samples)
    assert (c.steering.capacities != c.encoder.level_capacities
            or c.steering.dilate_capacities != st.dilate_capacities)


def test_fill_size_priors():
    cat = CategoryPoseConfig(object_ids=(3, 7), size_ref=0.1)
    out = fill_size_priors(cat, lambda o: (o / 10, 0.1, 0.1))
    assert out.size_ref == ((0.3, 0.1, 0.1), (0.7, 0.1, 0.1))
    assert fill_size_priors(out, lambda o: (1.0, 1.0, 1.0)) is out


def test_the_one_overflow_check():
    def apply(variables, x):
        return {"overflow": np.asarray([False, True]), "y": x * variables}

    pred = checked_predictor(apply, 2.0, ("x",), ("y",))
    with pytest.raises(CapacityOverflowError, match="1 cloud"):
        pred({"x": np.ones(2)})
    # a padding row (valid False) may overflow: it is not a prediction
    np.testing.assert_array_equal(pred({"x": np.ones(2), "valid": np.asarray([True, False])})["y"], [2, 2])
    check_overflow(3, {"overflow": 0.0})
    with pytest.raises(CapacityOverflowError, match="step 7"):
        check_overflow(7, {"overflow": 0.5})
