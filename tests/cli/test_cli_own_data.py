"""From the command line, on data our generator did not write: ``ssconv-jax train`` + ``evaluate``
on DenseFusion's Linemod_preprocessed layout (tests/foreign_densefusion.py) with the segnet test
masks and their lost detections, and on a BOP training set that ``ssconv-jax synth --models``
rendered from meshes made here with trimesh, and on a BOP train_pbr-style split (jpg colour).
All train a tiny network: slow."""

import json

import pytest

from ssconv_jax.cli import main
from tests.cli.cli_helpers import TINY_SETS
from tests.data.synth.test_user_models import write_user_models
from tests.foreign_densefusion import write_densefusion_dataset

pytestmark = pytest.mark.slow

STEPS = ("--set", "train.steps=3")


def results(folder):
    return json.loads((folder / "results.json").read_text())


def test_densefusion_train_evaluate_segnet(tmp_path, capsys):
    df = write_densefusion_dataset(tmp_path / "Linemod_preprocessed", n_frames=9)
    run = tmp_path / "run"
    assert main(["train", "--dataset", df.root, "--mask", "segnet", "--out", str(run), "--quiet",
                 *STEPS, *TINY_SETS]) == 0
    saved = json.loads((run / "config.json").read_text())["meta"]["run"]
    assert (saved["layout"], saved["test_mask"], saved["objects"]) == ("auto", "segnet", [1, 2, 10])
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(run), "--quiet"]) == 0  # the run's segnet masks
    out = capsys.readouterr().out
    print(out)
    assert "(segnet masks)" in out and "1 lost" in out
    for name in ("ape", "benchvise", "eggbox"):
        assert f"| {name} |" in out
    seg = results(run / "eval" / "Linemod_preprocessed-test-segnet")
    n_test = sum(len(v) for v in df.test.values())
    assert seg["summary"]["n_lost"] == len(df.lost) == 1
    assert len(seg["rows"]) == n_test
    assert seg["summary"]["config"]["masks"] == "segnet"
    assert {r["obj_id"]: r["metric"] for r in seg["rows"]} == {1: "ADD", 2: "ADD", 10: "ADD-S"}
    lost = [r for r in seg["rows"] if not r["predicted"]]
    assert [(r["obj_id"], r["im_id"]) for r in lost] == df.lost
    assert main(["evaluate", "--checkpoint", str(run), "--quiet", "--lost", "fail",
                 "--overwrite"]) == 0
    print(capsys.readouterr().out)
    failed = results(run / "eval" / "Linemod_preprocessed-test-segnet")["summary"]
    assert failed["config"]["on_empty"] == "fail" and failed["n_lost"] == 1
    # a lost detection counts in n (as wrong) with --lost fail, not with the default
    assert failed["per_object"]["1"]["count"] == len(df.test[1])
    assert seg["summary"]["per_object"]["1"]["count"] == len(df.test[1]) - 1
    assert main(["evaluate", "--checkpoint", str(run), "--quiet", "--mask", "gt"]) == 0
    print(capsys.readouterr().out)
    gt = results(run / "eval" / "Linemod_preprocessed-test")
    assert gt["summary"]["n_lost"] == 0 and len(gt["rows"]) == n_test


def test_synth_models_train_evaluate(tmp_path, capsys):
    write_user_models(tmp_path / "my_models")
    data = tmp_path / "mine"
    assert main(["synth", str(data), "--models", str(tmp_path / "my_models"), "--n-train", "6",
                 "--n-test", "2", "--width", "160", "--height", "120", "--quiet",
                 "--backend", "numpy"]) == 0
    run = tmp_path / "run"
    assert main(["train", "--dataset", str(data), "--out", str(run), "--quiet", *STEPS,
                 *TINY_SETS]) == 0
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(run), "--quiet"]) == 0
    out = capsys.readouterr().out
    print(out)
    res = results(run / "eval" / "mine-test")
    assert len(res["rows"]) == 3 * 2 and res["summary"]["n_lost"] == 0
    assert {r["obj_id"]: r["metric"] for r in res["rows"]} == {4: "ADD", 7: "ADD-S", 12: "ADD-S"}
    for o in (4, 7, 12):
        assert f"| obj_{o:06d} |" in out


def test_bop_train_pbr_jpg_train_evaluate(tmp_path, capsys):
    """A BOP ``train_pbr``-style split (colour as .jpg, as bop_toolkit's rule says for every pbr
    split) written without ssconv_jax: train on it and evaluate on it from the command line."""
    import os
    import shutil

    from tests.data.conftest import write_bop_fixture
    from tests.data.readers.test_bop_rules import convert_images

    root = write_bop_fixture(tmp_path / "lmo")
    shutil.move(os.path.join(root, "test"), os.path.join(root, "train_pbr"))
    convert_images(root, "train_pbr", ".jpg")
    run = tmp_path / "run"
    assert main(["train", "--dataset", str(root), "--out", str(run), "--quiet", *STEPS, *TINY_SETS,
                 "--set", "train_split=train_pbr", "--set", "test_split=train_pbr"]) == 0
    capsys.readouterr()
    assert main(["evaluate", "--checkpoint", str(run), "--quiet"]) == 0
    out = capsys.readouterr().out
    print(out)
    res = results(run / "eval" / "lmo-train_pbr")
    assert res["summary"]["n_samples"] == 4 and res["summary"]["n_lost"] == 0  # every annotation, read
    # bop_toolkit's name rule: <method>_<dataset>-<split>[-<split type>]
    assert (run / "eval" / "lmo-train_pbr" / "ssconvjax_lmo-train-pbr.csv").is_file()
