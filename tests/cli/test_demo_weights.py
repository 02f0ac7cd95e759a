"""The shipped weights of the instance cpu demo: ``ssconv-jax predict --checkpoint demo`` poses
the demo's objects in frames it never saw, with no training (slow: it compiles the demo-size
network). ADD(-S) is computed here from the PLY models and the ground truth, not by our metrics."""

import json
import os

import numpy as np
import pytest
import trimesh

from ssconv_jax.cli import main
from ssconv_jax.data.synth.bop_scenes import generate_bop_dataset
from ssconv_jax.pipelines.presets import instance_cpu, instance_cpu_weights

#: frames per object; a seed the demo's data (seed 0) does not use
N_TEST, SEED = 3, 321


def test_the_weights_ship_with_the_package_and_are_small():
    path = instance_cpu_weights()
    assert path.is_file() and path.stat().st_size < 3 * 2**20


@pytest.mark.slow
def test_predict_with_the_demo_weights_poses_the_demo_objects(tmp_path, capsys):
    demo = instance_cpu()
    objects = demo.data.objects
    root = tmp_path / "frames"
    generate_bop_dataset(root, 0, N_TEST, objects, seed=SEED, config=demo.data.synth,
                         progress=False)
    out = tmp_path / "pred"
    assert main(["predict", "--checkpoint", "demo", "--dataset", str(root), "--split", "test",
                 "--out", str(out), "--quiet"]) == 0
    poses = json.load(open(out / "poses.json"))
    rows = poses["rows"]
    # the shipped run config carries the demo preset's test-time steps
    assert poses["summary"]["views"] == instance_cpu().run.views.to_dict()
    assert poses["summary"]["refine"] == instance_cpu().run.refine.to_dict()
    info = json.load(open(root / "models" / "models_info.json"))
    assert sorted({r["obj_id"] for r in rows}) == sorted(objects)
    correct = []
    for r in rows:
        assert r["predicted"]
        entry = info[str(r["obj_id"])]
        pts = np.asarray(trimesh.load(os.path.join(root, "models", f"obj_{r['obj_id']:06d}.ply"),
                                      process=False).vertices) / 1000.0
        est = pts @ np.asarray(r["R"]).T + np.asarray(r["t_m"])
        gt = pts @ np.asarray(r["R_gt"]).T + np.asarray(r["t_gt_m"])
        if "symmetries_continuous" in entry or "symmetries_discrete" in entry:  # ADD-S
            err = np.mean(np.min(np.linalg.norm(est[:, None] - gt[None], axis=-1), axis=1))
        else:
            err = np.mean(np.linalg.norm(est - gt, axis=-1))
        correct.append(err < 0.1 * entry["diameter"] / 1000.0)
    # the demo scores ~90 % ADD(-S) on its own test frames; on these 12, well above chance
    assert np.mean(correct) >= 0.5, correct
