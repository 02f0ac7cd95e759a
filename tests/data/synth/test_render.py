"""Ray-cast rendering: geometry, masks, degradations, determinism."""

import numpy as np
import pytest

from ssconv_jax.data.sample import depth_to_points
from ssconv_jax.data.synth import raycast
from ssconv_jax.data.synth import render as rd
from ssconv_jax.data.synth.bop_scenes import SynthConfig, frame_rng, render_frame
from ssconv_jax.data.synth.meshes import get_object
from ssconv_jax.data.synth.poses import look_at_rotation, random_rotation, sample_pose


def _box_geometry(extents):
    import trimesh

    mesh = trimesh.creation.box(extents=extents)
    return rd.Geometry(mesh.vertices, mesh.faces, np.full((12, 3), 0.5, np.float32))


def test_linemod_camera_scaling():
    cam = rd.Camera.linemod()
    np.testing.assert_allclose(cam.K[[0, 1, 0, 1], [0, 1, 2, 2]],
                               [572.4114, 573.57043, 325.2611, 242.04899])
    small = rd.Camera.linemod(160, 120)
    assert small.K[0, 0] == pytest.approx(572.4114 / 4)
    # the image centre maps to the image centre
    assert (small.K[0, 2] + 0.5) * 4 == pytest.approx(cam.K[0, 2] + 0.5)


def test_box_face_depth_is_exact():
    cam = rd.Camera.linemod(160, 120)
    geom = _box_geometry((0.2, 0.2, 0.2))
    ren = rd.render_instances([rd.Instance(geom, np.eye(3), np.array([0.0, 0.0, 1.0]))], cam,
                              backend="numpy")
    hit = ren.depth > 0
    np.testing.assert_allclose(ren.depth[hit], 0.9, atol=1e-12)  # front face at z = 1 - 0.1
    # the silhouette is the projected square: |u - cx| <= fx * 0.1 / 0.9
    vv, uu = np.nonzero(hit)
    half = cam.K[0, 0] * 0.1 / 0.9
    assert np.abs(uu - cam.K[0, 2]).max() <= half
    assert np.abs(uu - cam.K[0, 2]).max() > half - 1
    assert ren.cos_incidence[hit].min() > 0.99 * 0.9  # all pixels face the camera


@pytest.mark.parametrize("obj_id", [1, 5, 7])
def test_backprojected_depth_lies_on_posed_mesh(obj_id, distance_to_mesh):
    cam = rd.Camera.linemod(320, 240)
    model = get_object(obj_id)
    rng = np.random.default_rng(obj_id)
    R, t = sample_pose(rng, cam.K, cam.width, cam.height, model.diameter / 2)
    ren = rd.render_instances([rd.Instance(rd.Geometry.from_object(model), R, t)], cam,
                              backend="numpy")
    mask = ren.visible_mask(0)
    assert mask.sum() > 200
    posed = model.vertices @ R.T + t
    # float depth: exact up to rounding
    z = np.where(mask, ren.depth, 0.0)
    rows, cols = np.nonzero(mask)
    pts = np.stack([(cols - cam.K[0, 2]) * z[rows, cols] / cam.K[0, 0],
                    (rows - cam.K[1, 2]) * z[rows, cols] / cam.K[1, 1], z[rows, cols]], 1)
    d = distance_to_mesh(pts, posed, model.faces)
    assert np.median(d) < 1e-6
    # stored uint16 depth (1 mm steps), read through the reader's back-projection
    depth_u16 = rd.quantize_depth(ren.depth, 1.0)
    pts16, _ = depth_to_points(depth_u16, cam.K, 1.0, mask)
    d16 = distance_to_mesh(pts16, posed, model.faces)
    assert np.median(d16) < 1e-3
    assert np.percentile(d16, 90) < 2e-3


@pytest.mark.skipif(not raycast.HAS_EMBREE, reason="embreex not installed")
def test_embree_matches_numpy():
    cam = rd.Camera.linemod(160, 120)
    model = get_object(3)
    R, t = random_rotation(np.random.default_rng(0)), np.array([0.01, 0.02, 0.7])
    inst = [rd.Instance(rd.Geometry.from_object(model), R, t)]
    a = rd.render_instances(inst, cam, backend="numpy")
    b = rd.render_instances(inst, cam, backend="embree")
    np.testing.assert_array_equal(a.depth > 0, b.depth > 0)
    np.testing.assert_allclose(a.depth, b.depth, atol=1e-6)


def test_occlusion_and_masks():
    cam = rd.Camera.linemod(160, 120)
    target = rd.Instance(_box_geometry((0.1, 0.1, 0.1)), np.eye(3), np.array([0.0, 0.0, 0.8]))
    occ = rd.Instance(_box_geometry((0.05, 0.2, 0.02)), np.eye(3), np.array([0.03, 0.0, 0.6]))
    ren = rd.render_instances([target, occ], cam, backend="numpy")
    full, vis = ren.full_mask(0), ren.visible_mask(0)
    assert vis.sum() < full.sum()
    assert not (vis & ~full).any()
    assert (ren.full_mask(1) & full).any()
    np.testing.assert_allclose(ren.depth[ren.visible_mask(1)], 0.59, atol=1e-12)


def test_background_plane_depth():
    cam = rd.Camera.linemod(160, 120)
    plane = rd.BackgroundPlane(np.array([0, 0, 1.5]), np.array([0.0, 0.0, -1.0]),
                               np.full((120, 160, 3), 0.5, np.float32))
    ren = rd.render_instances([], cam, plane, backend="numpy")
    np.testing.assert_allclose(ren.depth, 1.5)
    assert (ren.instance == -1).all()


def test_depth_noise_grows_with_distance():
    rng = np.random.default_rng(0)
    cos = np.ones((200, 200), np.float32)
    params = rd.DepthDegradation(dropout=0.0, grazing_drop=0.0, edge_drop=0.0)
    near = rd.degrade_depth(np.full((200, 200), 0.6), cos, rng, params)
    far = rd.degrade_depth(np.full((200, 200), 1.4), cos, rng, params)
    s_near, s_far = (near - 0.6).std(), (far - 1.4).std()
    assert s_near == pytest.approx(rd.axial_noise_sigma(0.6), rel=0.05)
    assert s_far == pytest.approx(rd.axial_noise_sigma(1.4), rel=0.05)
    assert s_far > 2 * s_near


def test_missing_pixels():
    rng = np.random.default_rng(1)
    depth = np.full((100, 100), 0.8)
    depth[:, 50:] = 1.0  # a depth edge
    cos = np.ones((100, 100), np.float32)
    cos[:10] = 0.05  # grazing rows
    params = rd.DepthDegradation(noise_scale=0.0, dropout=0.05, grazing_drop=1.0, edge_drop=1.0)
    out = rd.degrade_depth(depth, cos, rng, params)
    assert (out[:10] == 0).all()  # grazing
    assert (out[10:, 49:51] == 0).all()  # edge
    interior = out[10:, :40]
    assert 0.02 < (interior == 0).mean() < 0.09  # random dropout ~5 %
    np.testing.assert_array_equal(out[out > 0], depth[out > 0])
    clean = rd.degrade_depth(depth, cos, rng, rd.DepthDegradation.clean())
    np.testing.assert_array_equal(clean, depth)


def test_quantize_depth():
    q = rd.quantize_depth(np.array([[0.0, 0.7004, 0.70051]]), depth_scale=0.1)
    np.testing.assert_array_equal(q, [[0, 7004, 7005]])
    assert q.dtype == np.uint16


def test_render_frame_deterministic_per_seed():
    cam = rd.Camera.linemod(160, 120)
    a = render_frame(4, cam, frame_rng(3, "train", 4, 0), backend="numpy")
    b = render_frame(4, cam, frame_rng(3, "train", 4, 0), backend="numpy")
    c = render_frame(4, cam, frame_rng(4, "train", 4, 0), backend="numpy")
    for x, y in ((a.rgb, b.rgb), (a.depth, b.depth), (a.masks[0], b.masks[0])):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.depth, c.depth)
    assert not np.allclose(a.R[0], c.R[0])


def test_render_frame_content():
    cam = rd.Camera.linemod(160, 120)
    fr = render_frame(1, cam, frame_rng(0, "test", 1, 5), SynthConfig(), backend="numpy")
    assert fr.rgb.shape == (120, 160, 3) and fr.rgb.dtype == np.uint8
    assert fr.depth.shape == (120, 160) and fr.depth.dtype == np.uint16
    vis, full = fr.masks_visib[0], fr.masks[0]
    assert vis.sum() >= 0.3 * full.sum() > 0
    assert (fr.depth > 0).mean() > 0.8  # background plane
    z = np.linalg.norm(fr.t[0])
    assert 0.55 < fr.t[0][2] <= 1.2 and z < 1.5
    np.testing.assert_allclose(fr.R[0] @ fr.R[0].T, np.eye(3), atol=1e-12)


def test_look_at_rotation_sees_the_object():
    v = np.array([0.3, -0.5, 0.8])
    R = look_at_rotation(v)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # the camera sits at +view_dir: the model point on the view axis is in front of the camera
    np.testing.assert_allclose(R @ (v / np.linalg.norm(v)), [0, 0, -1], atol=1e-12)
