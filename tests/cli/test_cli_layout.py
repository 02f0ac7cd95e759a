"""``ssconv-jax train / evaluate --layout bop|densefusion --mask gt|segnet``: refused where they do
not apply (before any network is built), and run folders written before the two config fields
existed still load. The trainings on DenseFusion's layout are in test_cli_own_data.py (slow)."""

import json
import shutil

from ssconv_jax.cli import main
from ssconv_jax.pipelines.instance_run import load_instance_model
from tests.foreign_densefusion import write_densefusion_dataset


def one_error(capsys, *texts):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for t in texts:
        assert str(t) in err, err


def test_train_flags_are_checked_before_training(cli_dataset, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--task", "category", "--dataset", str(tmp_path), "--layout", "bop",
                 "--out", str(out)]) == 2
    one_error(capsys, "--layout does not apply to --task category")
    assert main(["train", "--dataset", str(cli_dataset), "--mask", "segnet", "--out", str(out),
                 "--quiet"]) == 2
    one_error(capsys, "--mask", "BOP dataset")
    df = write_densefusion_dataset(tmp_path / "Linemod_preprocessed", n_frames=3)
    assert main(["train", "--dataset", df.root, "--layout", "bop", "--out", str(out),
                 "--quiet"]) == 2
    one_error(capsys, "models_info.json", "not found")
    assert main(["train", "--dataset", df.root, "--layout", "linemod", "--out", str(out)]) == 2
    assert "--layout" in capsys.readouterr().err
    assert not (out / "checkpoints").exists()


def test_old_run_folders_load_and_evaluate_flags(interrupted_run, tmp_path, capsys):
    run = tmp_path / "old_run"
    shutil.copytree(interrupted_run["run"], run)
    doc = json.loads((run / "config.json").read_text())
    for section in ("run", "given"):  # a run written before the fields existed
        for key in ("layout", "test_mask"):
            doc["meta"][section].pop(key, None)
    (run / "config.json").write_text(json.dumps(doc))
    before = sorted(p.name for p in run.rglob("*"))
    _, _, config = load_instance_model(run, "latest")
    assert (config.layout, config.test_mask) == ("auto", "gt")
    # a BOP dataset has no segnet masks: refused, naming the flag (nothing is computed)
    assert main(["evaluate", "--checkpoint", str(run), "--which", "latest", "--mask", "segnet"]) == 2
    one_error(capsys, "--mask", "BOP dataset")
    assert sorted(p.name for p in run.rglob("*")) == before
