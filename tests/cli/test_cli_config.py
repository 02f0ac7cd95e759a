"""``ssconv-jax config``: the printed YAML is a full run config that ``--config`` loads back."""

import pytest
import yaml

from ssconv_jax.cli import main
from ssconv_jax.pipelines.registry import TASKS, get_task

# its module-scoped (or cached) runs and networks are built once: keep its tests on one worker
pytestmark = pytest.mark.xdist_group("cli_runs")


@pytest.mark.parametrize("task", sorted(TASKS))
def test_default_config_round_trips(task, tmp_path, capsys):
    spec = get_task(task)
    assert main(["config", "--task", task]) == 0
    text = capsys.readouterr().out
    path = tmp_path / "run.yaml"
    path.write_text(text)
    assert yaml.safe_load(text).keys() == spec.run_config().to_dict().keys()  # every key printed
    assert spec.run_config.load(path).to_dict() == spec.run_config().to_dict()


@pytest.mark.parametrize("task", sorted(TASKS))
def test_preset_config_round_trips(task, tmp_path, capsys):
    spec = get_task(task)
    for name, preset in spec.presets.items():
        assert main(["config", "--task", task, "--preset", name]) == 0
        path = tmp_path / f"{name}.yaml"
        path.write_text(capsys.readouterr().out)
        expected = preset().run.to_dict()
        assert spec.run_config.load(path).to_dict() == expected
        assert expected != spec.run_config().to_dict()  # a preset differs from the defaults


def test_config_applies_set(tmp_path, capsys):
    assert main(["config", "--set", "train.steps=7", "--set", "model.encoder.n_points=48"]) == 0
    d = yaml.safe_load(capsys.readouterr().out)
    assert d["train"]["steps"] == 7 and d["model"]["encoder"]["n_points"] == 48


def test_a_run_folders_config_json_is_a_config(tmp_path):
    from ssconv_jax.cli.errors import UsageError
    from ssconv_jax.cli.tasks import config_arg
    from ssconv_jax.training.run_files import CONFIG_FILE, save_run_config

    spec = get_task("instance")
    run = spec.presets["cpu"]().run
    run = type(run).from_dict({**run.to_dict(), "dataset": "data/lm", "objects": [2, 4]})
    save_run_config(tmp_path, run.train, {"task": "instance", "run": run.to_dict(),
                                          "given": {"dataset": "data/lm"}})
    assert config_arg(spec, tmp_path / CONFIG_FILE).to_dict() == run.to_dict()
    with pytest.raises(UsageError, match="config.json of a run of task 'instance', not of --task category"):
        config_arg(get_task("category"), tmp_path / CONFIG_FILE)
    assert main(["train", "--task", "category", "--config", str(tmp_path / CONFIG_FILE),
                 "--out", str(tmp_path / "run")]) == 2
