"""A tracking evaluation saves each track as .npz; ``ssconv-jax score`` on that folder gives
the evaluation's own numbers under both protocols (tiny network, 2 steps: plumbing only)."""

from __future__ import annotations

import json

import pytest

from ssconv_jax.cli import main
from ssconv_jax.pipelines.registry import get_task
from ssconv_jax.pipelines.run_config import apply_overrides
from ssconv_jax.pipelines.tracking_run import TrackingRunConfig

TINY = "{name: tiny_l1, stages: [[[2, 2]], [[2, 2]]]}"


@pytest.mark.slow
def test_saved_sequences_rescore_to_the_same_table(tmp_path):
    from ssconv_jax.data.synth.nocs_scenes import generate_nocs_dataset

    root = tmp_path / "nocs"
    generate_nocs_dataset(root, 2, 1, 3, seed=0, image_size=(320, 240), progress=False)
    cfg = apply_overrides(TrackingRunConfig(dataset=str(root)), [
        f"model.encoder.backbone={TINY}", "model.encoder.n_points=64", "model.head.kind=mlp",
        "model.head.hidden=[16]", "model.encoder.grid=16", "train.steps=2", "train.batch_size=4",
        "model.encoder.voxel_size=0.09375"])
    run = tmp_path / "trk"
    spec = get_task("tracking")
    spec.train(cfg, run, progress=False)
    rep = spec.evaluate(run, progress=False)
    seqs = run / "eval" / f"{root.name}-real_test" / "sequences"
    assert len(list(seqs.glob("*.npz"))) == rep.summary["tracks"] > 0
    out = tmp_path / "score.json"
    assert main(["score", str(seqs), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    for protocol in ("exact", "6pack"):
        assert doc[protocol]["mean"] == rep.summary["metrics"][protocol]["mean"]
