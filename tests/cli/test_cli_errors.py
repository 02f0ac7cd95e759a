"""User errors of ``ssconv-jax``: each exits 2 with exactly one line on stderr that names the
culprit (argument, file or key), and no traceback; Ctrl-C during training saves and exits 130.
(Fixtures: tests/cli/conftest.py.)
"""


import numpy as np
import pytest

import ssconv_jax.cli.tasks as tasks
from ssconv_jax.cli import main
from tests.cli.cli_helpers import INTERRUPT_STEP, TINY_SETS

# its module-scoped (or cached) runs and networks are built once: keep its tests on one worker
pytestmark = pytest.mark.xdist_group("cli_runs")


def one_error_line(capsys, *culprits, prefix="error: "):
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and lines[0].startswith("ssconv-jax "), err
    assert f": {prefix}" in lines[0], err
    for c in culprits:
        assert c in lines[0], (c, err)
    return lines[0]


def test_ctrl_c_during_training_saves_and_exits_130(interrupted_run):
    run, rc, err = interrupted_run["run"], interrupted_run["rc"], interrupted_run["err"]
    assert rc == 130, err
    assert err == (f"ssconv-jax train: interrupted: checkpoint at step {INTERRUPT_STEP} saved; "
                   "rerun the same command to resume\n")
    assert interrupted_run["logged"] == list(range(1, INTERRUPT_STEP + 1))
    assert interrupted_run["saved"] == [str(INTERRUPT_STEP)]  # the step it stopped at, saved
    assert run.is_dir()


def test_plain_ctrl_c_says_interrupted(monkeypatch, capsys):
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(tasks, "run_spec", interrupted)
    assert main(["evaluate", "--checkpoint", "x"]) == 130
    assert capsys.readouterr().err == "ssconv-jax evaluate: interrupted\n"


def test_missing_run_folder(tmp_path, capsys):
    missing = str(tmp_path / "no_such_run")
    assert main(["evaluate", "--checkpoint", missing]) == 2
    one_error_line(capsys, "ssconv-jax evaluate:", missing)
    cloud = tmp_path / "c.npy"
    np.save(cloud, np.zeros((4, 3), np.float32))
    assert main(["predict", "--checkpoint", missing, "--cloud", str(cloud)]) == 2
    one_error_line(capsys, "ssconv-jax predict:", missing)
    (tmp_path / "empty").mkdir()
    assert main(["evaluate", "--checkpoint", str(tmp_path / "empty")]) == 2
    one_error_line(capsys, str(tmp_path / "empty"))


@pytest.mark.parametrize("item, culprit", [
    ("train.nope=1", "nope"), ("nosection.x=1", "nosection"),
    ("model.encoder.n_points=abc", "n_points"),
    ("train.steps=abc", "steps"), ("steps", "steps"), ("train.steps=0", "steps"),
])
def test_bad_set_key_or_value(item, culprit, tmp_path, capsys):
    assert main(["train", "--out", str(tmp_path / "r"), "--set", item]) == 2
    one_error_line(capsys, "ssconv-jax train:", culprit)
    assert not (tmp_path / "r").exists()  # refused before anything is written
    assert main(["config", "--set", item]) == 2
    one_error_line(capsys, "ssconv-jax config:", culprit)


def test_wrong_dataset_root(tmp_path, capsys):
    root = tmp_path / "not_a_dataset"
    (root / "stuff").mkdir(parents=True)
    assert main(["train", "--dataset", str(root), "--out", str(tmp_path / "r"), "--quiet"]
                + TINY_SETS) == 2
    one_error_line(capsys, str(root))
    assert main(["train", "--dataset", str(tmp_path / "missing"), "--out", str(tmp_path / "r2"),
                 "--quiet"] + TINY_SETS) == 2
    one_error_line(capsys, str(tmp_path / "missing"))


def test_unknown_object_id_in_dataset(cli_dataset, tmp_path, capsys):
    assert main(["train", "--dataset", str(cli_dataset), "--objects", "99", "--out", str(tmp_path / "r"),
                 "--quiet"] + TINY_SETS) == 2
    one_error_line(capsys, "99")


def test_unknown_object_id_in_run(interrupted_run, tmp_path, capsys):
    run = interrupted_run["run"]
    assert main(["evaluate", "--checkpoint", str(run), "--which", "latest", "--objects", "99",
                 "--quiet"]) == 2
    one_error_line(capsys, "ssconv-jax evaluate:", "99")
    cloud = tmp_path / "c.npy"
    np.save(cloud, np.random.default_rng(0).normal(0, 0.03, (64, 3)).astype(np.float32) + [0, 0, 0.6])
    assert main(["predict", "--checkpoint", str(run), "--which", "latest", "--cloud", str(cloud),
                 "--obj-id", "99"]) == 2
    one_error_line(capsys, "ssconv-jax predict:", "99")


def test_evaluate_option_of_another_task(interrupted_run, capsys):
    assert main(["evaluate", "--checkpoint", str(interrupted_run["run"]), "--iou", "legacy"]) == 2
    one_error_line(capsys, "--iou")


def test_missing_or_invalid_config_file(tmp_path, capsys):
    missing = str(tmp_path / "nope.yaml")
    assert main(["train", "--config", missing, "--out", str(tmp_path / "r")]) == 2
    one_error_line(capsys, "ssconv-jax train:", missing)
    bad = tmp_path / "bad.yaml"
    bad.write_text("model: {n_points: [1,\ntrain: 3\n")
    assert main(["train", "--config", str(bad), "--out", str(tmp_path / "r")]) == 2
    one_error_line(capsys, str(bad))
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text("train: {stepz: 3}\n")
    assert main(["train", "--config", str(wrong), "--out", str(tmp_path / "r")]) == 2
    one_error_line(capsys, "stepz")


def test_unknown_preset_and_task(capsys):
    assert main(["config", "--preset", "nope"]) == 2
    one_error_line(capsys, "--preset", "nope", "cpu")
    assert main(["config", "--task", "nope"]) == 2
    one_error_line(capsys, "--task", "nope", "instance")


def test_debug_prints_the_traceback(tmp_path, capsys):
    assert main(["--debug", "evaluate", "--checkpoint", str(tmp_path / "none")]) == 2
    assert "Traceback" in capsys.readouterr().err


def test_a_bug_is_not_a_user_error(monkeypatch):
    def bug(name):
        raise RuntimeError("a bug")

    monkeypatch.setattr(tasks, "task_spec", bug)
    with pytest.raises(RuntimeError, match="a bug"):
        main(["config"])
