"""Run folders written under older key names still load (training/run_files.RENAMED_KEYS), with
one warning; the real rename of commit f2d6062 (the flat pose-network config)."""

import json
import warnings

import pytest

from ssconv_jax.common.config import ConfigError, rename_keys
from ssconv_jax.pipelines.instance_run import InstanceRunConfig
from ssconv_jax.training.run_files import load_run_config
from tests.old_run_layout import old_model_dict


def _write(folder, run: dict):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(json.dumps(
        {"train": {"steps": 4}, "meta": {"task": "instance", "run": run, "given": run}}))


@pytest.mark.parametrize("two_stage", [True, False])
def test_a_config_json_with_the_old_model_keys_loads_as_the_new(tmp_path, two_stage):
    new = InstanceRunConfig.from_dict({
        "objects": [2], "model": {"object_ids": [2], "head": {"kind": "mlp", "hidden": [8]},
                                  "encoder": {"grid": 16, "level_capacities": [40, 20, 10, 5]},
                                  "steering": {"levels": [0], "n_iter": 2} if two_stage else None}})
    run = new.to_dict()
    run["model"] = old_model_dict(run["model"])
    assert "encoder" not in run["model"] and run["model"]["head"] == "mlp"
    with pytest.raises(ConfigError):  # what broke old run folders
        InstanceRunConfig.from_dict(run)
    _write(tmp_path / "old", run)
    with pytest.warns(UserWarning, match="older key names") as rec:
        _, meta = load_run_config(tmp_path / "old")
    assert len(rec) == 1  # one warning for the file, listing the moves
    assert "model.backbone -> model.encoder.backbone" in str(rec[0].message)
    assert InstanceRunConfig.from_dict(meta["run"]) == new
    assert InstanceRunConfig.from_dict(meta["given"]) == new
    # a current file loads without a warning
    _write(tmp_path / "new", new.to_dict())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_run_config(tmp_path / "new")


def test_rename_keys_rules():
    table = (("a.old", "a.new"), ("flag", "part", "flag_to_section"), ("x", "part.x"),
             ("s", "s.kind"))
    out, done = rename_keys({"a": {"old": 1}, "flag": False, "x": 3, "s": "mlp"}, table)
    # a moved key, a flag that became an optional part (null: its old keys are dropped), a
    # flat value that became a key of a section of the same name
    assert out == {"a": {"new": 1}, "part": None, "s": {"kind": "mlp"}}
    assert done == ["a.old -> a.new", "flag -> part", "x -> (dropped: part is null)", "s -> s.kind"]
    data = {"a": {"old": 1, "new": 1}}
    assert rename_keys(data, table)[0] == data  # both, same value: nothing to do
    with pytest.raises(ConfigError, match="'a.old'.*'a.new'"):
        rename_keys({"a": {"old": 1, "new": 2}}, table, "f.json")
    assert rename_keys({"s": {"kind": "eq"}}, table) == ({"s": {"kind": "eq"}}, [])
