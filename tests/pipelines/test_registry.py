"""The task registry the CLI reads."""

import json

import pytest

from ssconv_jax.pipelines.driver import DemoConfig
from ssconv_jax.pipelines.registry import TASKS, get_task, task_of_run


def test_every_task_is_complete():
    assert list(TASKS) == ["instance", "category", "tracking"]
    for name, spec in TASKS.items():
        assert spec.name == name and "cpu" in spec.presets
        for preset in spec.presets.values():
            demo = preset()
            assert isinstance(demo, DemoConfig) and isinstance(demo.run, spec.run_config)
        assert callable(spec.train) and callable(spec.evaluate) and callable(spec.demo)
    assert TASKS["instance"].predict is not None and TASKS["category"].predict is None
    assert set(TASKS["instance"].presets) == {"cpu", "gpu"}


def test_unknown_task_and_preset():
    with pytest.raises(ValueError, match="instance, category, tracking"):
        get_task("pose")
    with pytest.raises(ValueError, match="preset: unknown 'tpu'"):
        get_task("category").demo("unused", "tpu")


def test_task_of_run(tmp_path):
    with pytest.raises(FileNotFoundError, match="is not a run folder \\(no config.json\\)"):
        task_of_run(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"train": {}, "meta": {"task": "tracking"}}))
    assert task_of_run(tmp_path) == "tracking"
    (tmp_path / "config.json").write_text(json.dumps({"train": {}, "meta": {}}))
    with pytest.raises(ValueError, match="no known task"):
        task_of_run(tmp_path)
