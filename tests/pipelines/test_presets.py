"""Typed demo presets: the same settings as the former preset dicts."""

from ssconv_jax.pipelines.presets import category_cpu, instance_cpu, instance_gpu, tracking_cpu


def test_instance_presets():
    p = instance_cpu()
    m, t = p.run.model, p.run.train
    assert p.data.objects == p.run.objects == (2, 4, 8, 11)
    assert (p.data.n_train, p.data.n_test, p.data.workers) == (250, 40, 2)
    assert p.data.synth.elevation_deg == (10.0, 80.0) and p.data.synth.inplane_deg == (-30.0, 30.0)
    e = m.encoder
    assert (e.n_points, e.grid, e.voxel_size, m.head.kind, m.steering.levels, e.bn_momentum,
            m.steering.n_iter) == (256, 32, 0.01, "mlp", (0, 1), 0.9, 2)
    assert (t.steps, t.batch_size, t.lr, t.decay_steps, t.log_every, t.checkpoint_every,
            t.eval_every) == (1400, 16, 0.01, 400, 25, 250, 250)
    assert p.run.eval_samples == 64 and p.run.sensor_noise.active  # the defaults: on
    g = instance_gpu()
    assert g.data.objects is None and (g.data.n_train, g.data.n_test, g.data.workers) == (1000, 100, 8)
    assert (g.run.model.encoder.n_points, g.run.model.head.kind, g.run.train.steps, g.run.eval_samples) == (
        1024, "equivariant", 30000, 512)


def test_category_and_tracking_presets():
    c = category_cpu()
    assert (c.data.n_train_scenes, c.data.n_test_scenes, c.data.frames_per_scene) == (30, 6, 16)
    assert c.data.synth.train_models == 24 and c.data.test_frames is None
    m = c.run.model
    e = m.encoder
    assert (e.n_points, e.grid, e.voxel_size, m.head.kind, m.steering.levels, m.steering.n_iter) == (
        256, 32, 0.015, "mlp", (0, 1), 2)
    assert (c.run.train.steps, c.run.train.checkpoint_every, c.run.eval_samples) == (800, 400, 96)
    tr = tracking_cpu()
    assert (tr.data.n_train_scenes, tr.data.n_test_scenes, tr.data.test_frames) == (24, 4, 40)
    assert tr.data.synth.train_models == 6
    assert (tr.run.model.encoder.n_points, tr.run.model.head.kind, tr.run.model.two_stage,
            tr.run.model.encoder.bn_momentum) == (256, "mlp", False, 0.9)
    assert tr.run.model.encoder.grid == 32 and tr.run.train.eval_every == 0
    # a preset's run config round-trips through its dict (what `ssconv-jax config` prints)
    for p in (instance_cpu(), instance_gpu(), c, tr):
        assert type(p.run).from_dict(p.run.to_dict()) == p.run
