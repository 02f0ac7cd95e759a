"""The split codes: one table that every synthetic generator seeds its streams with."""

import numpy as np
import pytest

from ssconv_jax.data.synth import bop_scenes, category_meshes, nocs_scenes
from ssconv_jax.data.synth.seeding import SPLIT_CODE, SPLITS


def test_codes_are_distinct_and_cover_the_splits():
    assert set(SPLIT_CODE) == set(SPLITS) == {"train", "test"}
    assert SPLIT_CODE == {"train": 0, "test": 1}  # part of the data: changing it changes every file
    assert len(set(SPLIT_CODE.values())) == len(SPLIT_CODE)


@pytest.fixture
def fresh_category_cache():
    category_meshes.category_model.cache_clear()
    yield
    category_meshes.category_model.cache_clear()


def test_the_three_generators_use_the_one_table(monkeypatch, fresh_category_cache):
    def streams():
        return (bop_scenes.frame_rng(3, "test", 1, 2).random(4),
                nocs_scenes.frame_rng(3, "test", 0, 5).random(4),
                category_meshes.category_model(6, "test", 0, 3).vertices)

    train = (bop_scenes.frame_rng(3, "train", 1, 2).random(4),
             nocs_scenes.frame_rng(3, "train", 0, 5).random(4),
             category_meshes.category_model(6, "train", 0, 3).vertices)
    test = streams()
    for a, b in zip(train, test, strict=True):  # the splits draw different streams ...
        assert a.shape != b.shape or not np.array_equal(a, b)
    category_meshes.category_model.cache_clear()
    monkeypatch.setitem(SPLIT_CODE, "test", SPLIT_CODE["train"])
    for a, b in zip(train, streams(), strict=True):  # ... only through SPLIT_CODE
        np.testing.assert_array_equal(a, b)
