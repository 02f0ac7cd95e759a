"""``ssconv-jax evaluate --lost exclude|fail``, ``--refine icp|none``, ``--views
consensus|none`` and ``--in-flight K``: the flags reach the task's evaluate, are refused for
tasks without them, and the instance task takes them (no network is built)."""

import inspect
import json

import pytest

import ssconv_jax.pipelines.registry as registry
from ssconv_jax.cli import main
from ssconv_jax.common.inflight import DEFAULT_IN_FLIGHT
from ssconv_jax.pipelines.driver import Report
from ssconv_jax.pipelines.instance_run import evaluate_instance


def toy_run(monkeypatch, tmp_path, evaluate):
    spec = registry.TaskSpec("toy", object, {}, None, evaluate, None, None)
    monkeypatch.setitem(registry.TASKS, "toy", spec)
    run = tmp_path / "toy_run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"meta": {"task": "toy"}}))
    return str(run)


def test_lost_flag_reaches_evaluate(monkeypatch, tmp_path, capsys):
    calls = []

    def evaluate(run_dir, *, dataset=None, split=None, objects=None, out_dir=None, progress=True,
                 lost="exclude"):
        calls.append(lost)
        return Report("toy table", {})

    run = toy_run(monkeypatch, tmp_path, evaluate)
    assert main(["evaluate", "--checkpoint", run, "--lost", "fail"]) == 0
    assert main(["evaluate", "--checkpoint", run]) == 0  # not given: the task's default
    assert calls == ["fail", "exclude"]
    assert main(["evaluate", "--checkpoint", run, "--lost", "drop"]) == 2
    assert "--lost" in capsys.readouterr().err


def test_lost_flag_is_refused_where_the_task_has_no_lost_detections(monkeypatch, tmp_path, capsys):
    def evaluate(run_dir, *, dataset=None, split=None, objects=None, out_dir=None, progress=True):
        return Report("toy table", {})

    run = toy_run(monkeypatch, tmp_path, evaluate)
    assert main(["evaluate", "--checkpoint", run, "--lost", "fail"]) == 2
    assert "--lost does not apply to toy runs" in capsys.readouterr().err


def test_instance_evaluate_takes_lost_and_checks_it_first(tmp_path):
    params = inspect.signature(registry.get_task("instance").evaluate).parameters
    assert params["lost"].default == "exclude"
    with pytest.raises(ValueError, match="lost"):  # before the (absent) run is opened
        evaluate_instance(tmp_path / "no_run", lost="drop")


@pytest.mark.parametrize("flag, on, off", [("--refine", "icp", "none"),
                                            ("--views", "consensus", "none")])
def test_refine_and_views_flags_reach_evaluate_as_switches(monkeypatch, tmp_path, capsys, flag,
                                                          on, off):
    key, calls = flag[2:], []

    def evaluate(run_dir, *, dataset=None, split=None, objects=None, out_dir=None, progress=True,
                 refine=None, views=None):
        calls.append({"refine": refine, "views": views}[key])
        return Report("toy table", {})

    run = toy_run(monkeypatch, tmp_path, evaluate)
    for flags in ([flag, off], [flag, on], []):
        assert main(["evaluate", "--checkpoint", run, *flags]) == 0
    assert calls == [False, True, None]  # not given: the run's own setting
    assert main(["evaluate", "--checkpoint", run, flag, "yes"]) == 2
    assert flag in capsys.readouterr().err
    assert inspect.signature(registry.get_task("instance").evaluate).parameters[key].default is None
    assert key not in inspect.signature(registry.get_task("category").evaluate).parameters


def test_in_flight_flag_reaches_evaluate_and_is_checked(monkeypatch, tmp_path, capsys):
    calls = []

    def evaluate(run_dir, *, dataset=None, split=None, objects=None, out_dir=None, progress=True,
                 in_flight=2):
        calls.append(in_flight)
        return Report("toy table", {})

    run = toy_run(monkeypatch, tmp_path, evaluate)
    assert main(["evaluate", "--checkpoint", run, "--in-flight", "1"]) == 0
    assert main(["evaluate", "--checkpoint", run]) == 0
    assert calls == [1, 2]
    for bad in ("0", "two", "-1"):
        assert main(["evaluate", "--checkpoint", run, "--in-flight", bad]) == 2
        assert "--in-flight" in capsys.readouterr().err
    for task in ("instance", "category"):
        params = inspect.signature(registry.get_task(task).evaluate).parameters
        assert params["in_flight"].default == DEFAULT_IN_FLIGHT == 2
    assert "in_flight" not in inspect.signature(registry.get_task("tracking").evaluate).parameters
