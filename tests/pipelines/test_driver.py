"""The shared run drivers: one results folder per dataset and split, never overwritten
(unless asked)."""

import json

import pytest

from ssconv_jax.pipelines.driver import eval_folder, results_folder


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


def test_results_folder_never_overwrites_without_being_asked(tmp_path):
    run = tmp_path / "run"
    folder = results_folder(run, tmp_path / "data", "test", ("results.json",))
    assert folder == eval_folder(run, tmp_path / "data", "test") and folder.is_dir()
    (folder / "results.json").write_text("earlier")
    with pytest.raises(FileExistsError, match="results.json holds the results of an earlier"):
        results_folder(run, tmp_path / "data", "test", ("results.json", "other.csv"))
    assert (folder / "results.json").read_text() == "earlier"
    assert results_folder(run, tmp_path / "data", "test", ("results.json",), overwrite=True) == folder
    out = results_folder(run, None, "test", ("results.json",), out_dir=tmp_path / "elsewhere")
    assert out == tmp_path / "elsewhere" and out.is_dir()
