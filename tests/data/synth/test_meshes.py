"""The procedural object library: sizes, centring, closedness, symmetry, BOP model files."""

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.synth import meshes

LIB = meshes.object_library()


def test_library_size_and_symmetry_counts():
    assert len(LIB) >= 10
    sym = [m for m in LIB.values() if m.symmetric]
    assert len(sym) >= 2
    assert len(LIB) - len(sym) >= 8
    assert len({m.name for m in LIB.values()}) == len(LIB)


@pytest.mark.parametrize("obj_id", meshes.SYNTH_OBJECT_IDS)
def test_mesh_size_centre_and_closed(obj_id):
    m = LIB[obj_id]
    assert 0.08 <= m.extent.max() <= 0.30
    assert 0.08 <= m.diameter <= 0.30
    lo, hi = m.vertices.min(0), m.vertices.max(0)
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12)
    # each part closed with outward normals (the renderer culls back faces)
    for part in m.mesh.split(only_watertight=False):
        assert part.is_watertight
        assert part.volume > 0
    # dense vertices, like a scanned model
    edges = np.linalg.norm(np.diff(m.vertices[m.faces][:, [0, 1, 2, 0]], axis=1), axis=-1)
    assert edges.max() <= meshes.MAX_EDGE + 1e-9
    assert m.vertex_colors.shape == (len(m.vertices), 3)
    assert m.vertex_colors.dtype == np.uint8


def _candidate_rotations():
    """The cube group (24) without identity, plus n-fold turns about each axis."""
    rots = [r for r in Rotation.create_group("O").as_matrix()
            if not np.allclose(r, np.eye(3))]
    for axis in np.eye(3):
        for n in range(2, 9):
            rots.append(Rotation.from_rotvec(axis * 2 * np.pi / n).as_matrix())
    return rots


@pytest.mark.parametrize("obj_id", [i for i in meshes.SYNTH_OBJECT_IDS if not LIB[i].symmetric])
def test_asymmetric_objects_have_no_accidental_symmetry(obj_id, distance_to_mesh):
    m = LIB[obj_id]
    pts = m.vertices[:: max(1, len(m.vertices) // 600)]
    # under every candidate rotation at least 10 % of the points leave the surface by > 4 % of
    # the diameter (a true symmetry maps every point onto the surface)
    worst = min(np.quantile(distance_to_mesh(pts @ R.T, m.vertices, m.faces), 0.9)
                for R in _candidate_rotations())
    assert worst > 0.04 * m.diameter, worst / m.diameter


@pytest.mark.parametrize("obj_id", [i for i in meshes.SYNTH_OBJECT_IDS if LIB[i].symmetric])
def test_symmetric_objects_are_symmetric_about_z(obj_id, distance_to_mesh):
    m = LIB[obj_id]
    pts = m.vertices[:: max(1, len(m.vertices) // 600)]
    for angle in (0.3, 1.1, 2.0, 3.0):
        R = Rotation.from_rotvec([0, 0, angle]).as_matrix()
        assert distance_to_mesh(pts @ R.T, m.vertices, m.faces).max() < 0.002 * m.diameter
    # a tilt is not a symmetry
    tilt = Rotation.from_rotvec([np.pi / 2, 0, 0]).as_matrix()
    assert distance_to_mesh(pts @ tilt.T, m.vertices, m.faces).mean() > 0.02 * m.diameter


def test_build_is_deterministic():
    a = meshes._build.__wrapped__(1)
    b = meshes._build.__wrapped__(1)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.vertex_colors, b.vertex_colors)


def test_unknown_object_id():
    with pytest.raises(ValueError, match="obj_id"):
        meshes.get_object(99)


def test_write_models_bop_fields(tmp_path):
    models = meshes.object_library([1, 2])
    meshes.write_models(tmp_path, models)
    info = json.loads((tmp_path / "models_info.json").read_text())
    assert set(info) == {"1", "2"}
    for key in ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"):
        assert key in info["1"]
    assert "symmetries_continuous" not in info["1"]
    assert info["2"]["symmetries_continuous"] == [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
    mesh = trimesh.load(tmp_path / "obj_000001.ply", process=False)
    np.testing.assert_allclose(mesh.vertices, models[1].vertices * 1000.0, atol=1e-3)
    np.testing.assert_allclose(info["1"]["size_x"], models[1].extent[0] * 1000.0)
    np.testing.assert_allclose(info["1"]["diameter"], models[1].diameter * 1000.0)
    np.testing.assert_allclose(info["1"]["min_z"], models[1].vertices[:, 2].min() * 1000.0)
    assert mesh.visual.vertex_colors.shape[0] == len(models[1].vertices)


def test_write_models_merges_into_an_existing_folder(tmp_path):
    meshes.write_models(tmp_path, meshes.object_library([1]))
    first = (tmp_path / "obj_000001.ply").read_bytes()
    meshes.write_models(tmp_path, meshes.object_library([2]))
    info = json.loads((tmp_path / "models_info.json").read_text())
    assert sorted(info) == ["1", "2"]  # the earlier object is kept
    assert (tmp_path / "obj_000001.ply").read_bytes() == first
    meshes.write_models(tmp_path, meshes.object_library([1]))  # the same object again: fine


def test_write_models_refuses_to_change_what_an_id_means(tmp_path):
    meshes.write_models(tmp_path, meshes.object_library([1]))
    info_path = tmp_path / "models_info.json"
    info = json.loads(info_path.read_text())
    info["1"]["diameter"] *= 2  # as if object 1 of this root were another model
    info_path.write_text(json.dumps(info))
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    with pytest.raises(DatasetFormatError, match="object 1 is already another object"):
        meshes.write_models(tmp_path, meshes.object_library([1, 2]))
    (tmp_path / "obj_000003.ply").write_bytes(b"a foreign model")
    with pytest.raises(DatasetFormatError, match="obj_000003.ply: exists, but"):
        meshes.write_models(tmp_path, meshes.object_library([3]))
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert after == {**before, "obj_000003.ply": b"a foreign model"}  # nothing written
    info_path.write_text("[1, 2]")
    with pytest.raises(DatasetFormatError, match="cannot merge"):
        meshes.write_models(tmp_path, meshes.object_library([2]))
