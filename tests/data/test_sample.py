"""Shared reading helpers of the data layer."""

import pytest

from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.sample import int_keyed


def test_int_keyed_reads_json_int_keys_and_names_the_file():
    assert int_keyed({"1": "a", "12": "b"}, "x.json", "scene_gt") == {1: "a", 12: "b"}
    assert int_keyed({3: "yaml keys are ints already"}, "gt.yml", "gt") == {3: "yaml keys are ints already"}
    with pytest.raises(DatasetFormatError, match=r"x\.json.*scene_gt: a key is not an integer.*'abc'"):
        int_keyed({"1": 0, "abc": 1}, "x.json", "scene_gt")
    with pytest.raises(DatasetFormatError, match="x.json.*expected a mapping, got list"):
        int_keyed([1, 2], "x.json", "scene_gt")
