"""``ssconv-jax demo | train | evaluate | predict``: the commands read the task registry (a toy
task registered here receives exactly what the flags say), and a real tiny instance run is
resumed after Ctrl-C and evaluated through the CLI."""

import json
from dataclasses import dataclass, field

import numpy as np
import pytest
import yaml

import ssconv_jax.pipelines.registry as registry
from ssconv_jax.cli import main
from ssconv_jax.common.config import ConfigMixin
from ssconv_jax.pipelines.driver import DemoConfig, Report
from tests.cli.cli_helpers import STEPS, logged_steps

# its module-scoped (or cached) runs and networks are built once: keep its tests on one worker
pytestmark = pytest.mark.xdist_group("cli_runs")


# ----------------------------------------------------------------------------- a toy task
@dataclass
class ToyTrain(ConfigMixin):
    steps: int = 2


@dataclass
class ToyRun(ConfigMixin):
    dataset: str | None = None
    objects: tuple[int, ...] | None = None
    width: int = 1
    train: ToyTrain = field(default_factory=ToyTrain)


@pytest.fixture
def toy(monkeypatch, tmp_path):
    calls = {}

    def train(config, out_dir, *, resume=True, progress=True, stop_after=None):
        calls["train"] = dict(config=config, out_dir=out_dir, resume=resume, progress=progress)
        return {"state": None, "summary": {"steps": config.train.steps, "train_seconds": 1.0,
                                           "best_metric": "acc", "best_value": 0.5, "best_step": 1}}

    def evaluate(run_dir, *, dataset=None, split=None, objects=None, out_dir=None, progress=True,
                 which="latest", iou_method="exact"):
        calls["evaluate"] = dict(run_dir=run_dir, dataset=dataset, split=split, objects=objects,
                                 out_dir=out_dir, progress=progress, which=which, iou_method=iou_method)
        return Report("toy table", {})

    def demo(out_dir, preset="cpu", *, progress=True, overrides=None):
        calls["demo"] = dict(out_dir=out_dir, preset=preset, progress=progress, overrides=overrides)
        return Report("toy demo table", {})

    def predict(run_dir, points, rgb=None, obj_id=None, n_iter=None, which="best"):
        calls["predict"] = dict(points=points, obj_id=obj_id, n_iter=n_iter, which=which)
        eye = np.eye(3)
        return {"R": eye, "t": np.ones(3), "R1": eye, "t1": np.zeros(3), "obj_id": obj_id or 1,
                "n_points_in": len(points), "time_s": 0.0}

    presets = {"small": lambda: DemoConfig("small", ToyRun(width=7), None)}
    spec = registry.TaskSpec("toy", ToyRun, presets, train, evaluate, demo, predict)
    monkeypatch.setitem(registry.TASKS, "toy", spec)
    run = tmp_path / "toy_run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"meta": {"task": "toy"}}))
    return calls, run


def test_train_passes_config_flags_and_sets(toy, tmp_path, capsys):
    calls, _ = toy
    cfg = tmp_path / "toy.yaml"
    cfg.write_text("width: 3\ntrain: {steps: 9}\n")
    assert main(["train", "--task", "toy", "--config", str(cfg), "--dataset", "data/x", "--objects",
                 "4,5", "--set", "train.steps=11", "--out", str(tmp_path / "o"), "--no-resume",
                 "--quiet"]) == 0
    got = calls["train"]
    assert got["config"] == ToyRun(dataset="data/x", objects=(4, 5), width=3, train=ToyTrain(11))
    assert got["resume"] is False and got["progress"] is False
    assert "trained 11 steps in 1 s; best acc = 0.5 (step 1)" in capsys.readouterr().out


def test_evaluate_reads_the_task_from_the_run_and_passes_its_options(toy, capsys):
    calls, run = toy
    assert main(["evaluate", "--checkpoint", str(run), "--split", "s", "--objects", "1",
                 "--iou", "legacy", "--quiet"]) == 0
    assert capsys.readouterr().out == "toy table\n"
    assert calls["evaluate"] == dict(run_dir=str(run), dataset=None, split="s", objects=[1], out_dir=None,
                                     progress=False, which="latest", iou_method="legacy")
    # an option the task does not take is refused, naming the flag
    assert main(["evaluate", "--checkpoint", str(run), "--n-iter", "2"]) == 2
    assert "--n-iter does not apply to toy runs" in capsys.readouterr().err


def test_demo_and_config_use_the_task_presets(toy, tmp_path, capsys):
    calls, _ = toy
    assert main(["demo", "--task", "toy", "--preset", "small", "--set", "width=2",
                 "--out", str(tmp_path / "d")]) == 0
    assert capsys.readouterr().out == "toy demo table\n"
    assert calls["demo"] == dict(out_dir=str(tmp_path / "d"), preset="small", progress=True,
                                 overrides=["width=2"])
    assert main(["demo", "--task", "toy"]) == 2  # the toy has no "cpu" preset
    assert "'small'" in capsys.readouterr().err
    assert main(["config", "--task", "toy", "--preset", "small"]) == 0
    assert yaml.safe_load(capsys.readouterr().out)["width"] == 7


def test_predict_cloud_to_stdout_and_file(toy, tmp_path, capsys):
    calls, run = toy
    cloud = tmp_path / "c.npy"
    np.save(cloud, np.zeros((5, 3), np.float32))
    assert main(["predict", "--checkpoint", str(run), "--cloud", str(cloud), "--obj-id", "3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["R"] == np.eye(3).tolist() and out["obj_id"] == 3 and out["n_points_in"] == 5
    assert calls["predict"]["which"] == "best" and calls["predict"]["obj_id"] == 3
    assert main(["predict", "--checkpoint", str(run), "--cloud", str(cloud), "--out",
                 str(tmp_path / "p.json")]) == 0
    assert json.loads((tmp_path / "p.json").read_text())["t_m"] == [1.0, 1.0, 1.0]
    assert main(["predict", "--checkpoint", str(run), "--depth", "d.png"]) == 2  # no mask / camera
    assert "--cloud" in capsys.readouterr().err


def test_predict_of_a_task_without_predict(toy, monkeypatch, capsys):
    _, run = toy
    spec = registry.TASKS["toy"]
    monkeypatch.setitem(registry.TASKS, "toy", registry.TaskSpec(
        spec.name, spec.run_config, spec.presets, spec.train, spec.evaluate, spec.demo, None))
    assert main(["predict", "--checkpoint", str(run), "--cloud", "c.npy"]) == 2
    assert "has no predict" in capsys.readouterr().err


# ----------------------------------------------------------------------------- a real run
def test_rerunning_the_interrupted_command_resumes(interrupted_run, capsys):
    run, argv = interrupted_run["run"], interrupted_run["argv"]
    assert interrupted_run["rc"] == 130
    assert main(argv) == 0  # "rerun the same command to resume"
    assert f"trained {STEPS} steps" in capsys.readouterr().out
    assert logged_steps(run) == list(range(1, STEPS + 1))  # continued at INTERRUPT_STEP + 1


def test_evaluate_prints_the_task_report(interrupted_run, capsys):
    run = interrupted_run["run"]
    assert main(["evaluate", "--checkpoint", str(run), "--which", "latest", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "mean ADD(-S) accuracy" in out
    assert list(run.glob("eval/*/results.json"))
