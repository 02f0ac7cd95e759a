"""The shared run drivers: one results folder per dataset and split, never overwritten."""

import json

from ssconv_jax.pipelines.driver import eval_folder


def test_eval_folder_per_dataset_and_split(tmp_path):
    run = tmp_path / "run"
    a = eval_folder(run, tmp_path / "data", "real/test")
    assert a == run / "eval" / "data-real_test"
    assert json.loads((a / "source.json").read_text())["split"] == "real/test"
    assert eval_folder(run, tmp_path / "data", "real/test") == a  # the same source: same folder
    assert eval_folder(run, tmp_path / "data", "train") != a
    # another dataset whose folder has the same name gets its own folder
    other = eval_folder(run, tmp_path / "elsewhere" / "data", "real/test")
    assert other != a and other.name.startswith("data-real_test-")
    assert json.loads((a / "source.json").read_text())["dataset"] == str(tmp_path / "data")
