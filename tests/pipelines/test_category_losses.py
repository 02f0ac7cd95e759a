"""The category loss options (ours and the original's) and the category_gpu preset."""

from __future__ import annotations

import numpy as np
import pytest

from ssconv_jax.common.config import ConfigError
from ssconv_jax.pipelines.category_run import CategoryLoss, CategoryRunConfig
from ssconv_jax.pipelines.category_task import _nocs_loss, _pose_size_loss
from ssconv_jax.pipelines.presets import category_cpu, category_gpu
from ssconv_jax.pipelines.registry import get_task


def test_loss_options_by_hand():
    R_gt = np.eye(3, dtype=np.float32)[None]
    R = R_gt.copy()
    R[0, :, 0] = [0.0, 1.0, 0.0]  # first column off by sqrt(2), the others exact
    b = {"R": R_gt, "t": np.zeros((1, 3), np.float32), "size": np.zeros((1, 3), np.float32)}
    t = np.array([[0.03, 0.0, 0.04]], np.float32)  # 5 cm
    s = np.array([[0.0, 0.12, 0.0]], np.float32)
    rot_sum, tr_grid, sz_grid = _pose_size_loss(R, t, s, b, 0.24, "sum")
    rot_mean, tr_m, sz_m = _pose_size_loss(R, t, s, b, 1.0, "mean")
    assert float(rot_sum[0]) == pytest.approx(np.sqrt(2), rel=1e-6)
    assert float(rot_mean[0]) == pytest.approx(np.sqrt(2) / 3, rel=1e-6)  # a third of ours
    assert float(tr_grid[0]) == pytest.approx(0.05 / 0.24, rel=1e-6)
    assert float(tr_m[0]) == pytest.approx(0.05, rel=1e-6) and float(sz_m[0]) == pytest.approx(0.12)
    nb = {"nocs": np.zeros((1, 2, 3), np.float32), "valid_points": np.array([[True, False]])}
    nocs = np.array([[[0.3, 0.4, 0.0], [9.0, 9.0, 9.0]]], np.float32)  # the 2nd point is padding
    assert float(_nocs_loss(nocs, nb, "l1")[0]) == pytest.approx(0.7, rel=1e-6)
    assert float(_nocs_loss(nocs, nb, "l2")[0]) == pytest.approx(0.5, rel=1e-6)


def test_category_gpu_preset_is_the_original_and_cpu_is_unchanged():
    g = get_task("category").presets["gpu"]()
    assert g.name == "gpu" and g.run == category_gpu().run
    e, m, r = g.run.model.encoder, g.run.model, g.run
    assert (e.backbone, e.n_points, e.grid, e.voxel_size) == ("plain24", 1024, 64, 0.015)
    assert m.head.kind == "mlp" and m.steering.levels is None and m.two_stage
    assert r.loss == CategoryLoss("mean", "metre", "l2") == CategoryLoss.original()
    assert (r.augment_rot_deg, r.augment_trans_m, r.vote_weight, r.nocs_weight) == (0, 0, 0, 1)
    assert not r.sensor_noise.active  # the original trains on the clouds as read
    assert (r.train.batch_size, r.train.lr, r.train.b1, r.train.decay_steps, r.train.steps) == (
        64, 0.01, 0.5, 10000, 100000)
    c = category_cpu().run
    assert c.loss == CategoryLoss() and (c.augment_rot_deg, c.augment_trans_m) == (5.0, 0.02)
    assert type(g.run).from_dict(g.run.to_dict()) == g.run
    with pytest.raises(ConfigError, match="CategoryLoss.rotation"):
        CategoryRunConfig.from_dict({"loss": {"rotation": "median"}})
    with pytest.raises(ConfigError, match="weight of real/train must be > 0"):
        CategoryRunConfig.from_dict({"train_subsets": [["real/train", 0]]})


def test_sensor_noise_is_on_for_category_runs_and_refused_for_relative_inputs():
    from ssconv_jax.models.category import CategoryPoseNet
    from ssconv_jax.models.configs import CategoryPoseConfig
    from ssconv_jax.pipelines.category_task import category_task
    from ssconv_jax.pipelines.sensor_noise import SensorNoise

    assert CategoryRunConfig().sensor_noise == SensorNoise() and category_cpu().run.sensor_noise.active
    net = CategoryPoseNet(CategoryPoseConfig())
    with pytest.raises(ValueError, match="noise: the sensor degradations need camera-frame"):
        category_task(net, relative=True, noise=SensorNoise())
    category_task(net, relative=True, noise=SensorNoise.off())  # nothing to degrade: accepted
    off = CategoryRunConfig.from_dict({"sensor_noise": SensorNoise.off().to_dict()})
    assert not off.sensor_noise.active
