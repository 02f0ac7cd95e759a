"""``ssconv-jax synth --models DIR``: a user's own BOP models (meshes made here with trimesh, not
by our generator, saved as BOP PLY in mm with a models_info.json) rendered into a BOP training
set that BopDataset reads back: poses, symmetries from models_info, the files copied as given,
and clear errors for broken model folders."""

import json
import os

import numpy as np
import pytest
import trimesh
from trimesh.remesh import subdivide_to_size

from ssconv_jax.cli import main
from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.readers.bop import BopDataset
from ssconv_jax.data.synth.bop_scenes import generate_bop_dataset
from ssconv_jax.data.synth.user_models import load_user_models

SIZE = ("--width", "128", "--height", "96")


def write_user_models(folder):
    """A box (no symmetry declared), a cylinder (continuous symmetry about z) and a prism
    (discrete: a half turn about z), subdivided like scanned meshes, in mm, vertex colours."""
    folder.mkdir(parents=True)
    meshes = {
        4: (trimesh.creation.box(extents=(90.0, 50.0, 35.0)), (200, 60, 40), {}),
        7: (trimesh.creation.cylinder(radius=30.0, height=100.0, sections=32), (40, 90, 200),
            {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}),
        12: (trimesh.creation.box(extents=(70.0, 30.0, 60.0)), (60, 180, 60),
             {"symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}),
    }
    info = {}
    for obj_id, (mesh, colour, sym) in meshes.items():
        v, f = subdivide_to_size(mesh.vertices, mesh.faces, max_edge=10.0)
        m = trimesh.Trimesh(v, f, vertex_colors=np.tile((*colour, 255), (len(v), 1)), process=False)
        (folder / f"obj_{obj_id:06d}.ply").write_bytes(
            trimesh.exchange.ply.export_ply(m, encoding="binary"))
        hull = m.convex_hull.vertices
        diameter = float(np.sqrt(((hull[:, None] - hull[None]) ** 2).sum(-1).max()))
        lo, size = v.min(0), v.max(0) - v.min(0)
        info[str(obj_id)] = {"diameter": diameter, **{f"min_{c}": float(lo[i]) for i, c in enumerate("xyz")},
                             **{f"size_{c}": float(size[i]) for i, c in enumerate("xyz")}, **sym}
    (folder / "models_info.json").write_text(json.dumps(info, indent=2))
    return {o: (trimesh.Trimesh(*subdivide_to_size(m.vertices, m.faces, max_edge=10.0), process=False))
            for o, (m, _, _) in meshes.items()}


@pytest.fixture(scope="module")
def user(tmp_path_factory):
    root = tmp_path_factory.mktemp("user")
    meshes = write_user_models(root / "my_models")
    out = root / "mine"
    assert main(["synth", str(out), "--models", str(root / "my_models"), "--n-train", "2",
                 "--n-test", "1", *SIZE, "--quiet", "--backend", "numpy", "--clean"]) == 0
    return root, out, meshes


def test_synth_models_reads_back(user, distance_to_mesh):
    root, out, meshes = user
    for obj_id in meshes:  # the user's files, byte for byte
        name = f"obj_{obj_id:06d}.ply"
        assert (out / "models" / name).read_bytes() == (root / "my_models" / name).read_bytes()
    info = json.loads((out / "models" / "models_info.json").read_text())
    assert info == json.loads((root / "my_models" / "models_info.json").read_text())
    for split, n in (("train", 2), ("test", 1)):
        ds = BopDataset(out, split)
        assert ds.symmetry_source == "models_info" and ds.symmetric_ids == {7, 12}
        assert sorted({a.obj_id for a in ds.index}) == [4, 7, 12]
        assert len(ds) == 3 * n
        for s in ds:
            assert s.symmetric == (s.obj_id in (7, 12))
            mesh = meshes[s.obj_id]
            # clean depth: the cloud, taken back to the model frame, lies on the user's mesh
            local = (s.points.astype(np.float64) - s.t) @ s.R * 1000.0
            d = distance_to_mesh(local, mesh.vertices, mesh.faces)
            assert len(s.points) > 10 and np.percentile(d, 95) < 1.5
            assert s.model_points.shape[0] == len(mesh.vertices)


def test_objects_select_among_the_models(user, tmp_path):
    root, _, _ = user
    generate_bop_dataset(tmp_path / "one", 1, 0, objects=[7], image_size=(64, 48), progress=False,
                         backend="numpy", models_dir=root / "my_models")
    assert sorted(json.loads((tmp_path / "one" / "models" / "models_info.json").read_text())) == ["7"]
    with pytest.raises(DatasetFormatError, match=r"unknown object ids \[5\]"):
        load_user_models(root / "my_models", [5])


def broken(tmp_path, user):
    """A copy of the user's model folder to break."""
    root, _, _ = user
    d = tmp_path / "models"
    d.mkdir()
    for p in (root / "my_models").iterdir():
        (d / p.name).write_bytes(p.read_bytes())
    return d


def expect(path, text, fn):
    with pytest.raises(DatasetFormatError) as info:
        fn()
    assert os.fspath(path) in str(info.value) and text in str(info.value)


def test_broken_model_folders(user, tmp_path):
    d = broken(tmp_path, user)
    ply, info_path = d / "obj_000007.ply", d / "models_info.json"
    ply.write_bytes(ply.read_bytes()[:300])  # truncated
    expect(ply, "PLY", lambda: load_user_models(d))
    ply.write_text("not a ply at all\n")
    expect(ply, "PLY", lambda: load_user_models(d))
    ply.unlink()
    expect(ply, "not found", lambda: load_user_models(d))
    expect(tmp_path / "nope", "not found", lambda: load_user_models(tmp_path / "nope"))
    info_path.write_text('{"4": {"diameter": 1')
    expect(info_path, "invalid JSON", lambda: load_user_models(d))
    info_path.write_text('{"4": {"size_x": 1}}')
    expect(info_path, "diameter", lambda: load_user_models(d))
    info_path.write_text(json.dumps({"4": {"diameter": 105.0, "symmetries_discrete": [[1, 0, 0]]}}))
    expect(info_path, "symmetries_discrete[0]", lambda: load_user_models(d))
    info_path.unlink()
    expect(info_path, "not found", lambda: load_user_models(d))


def test_mesh_in_metres_is_refused(user, tmp_path):
    d = broken(tmp_path, user)
    mesh = trimesh.load(d / "obj_000004.ply", process=False)
    mesh.vertices = mesh.vertices / 1000.0
    (d / "obj_000004.ply").write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="binary"))
    expect(d / "obj_000004.ply", "millimetres", lambda: load_user_models(d, [4]))


def test_synth_models_cli_errors(user, tmp_path, capsys):
    d = broken(tmp_path, user)
    (d / "obj_000012.ply").unlink()
    assert main(["synth", str(tmp_path / "out"), "--models", str(d), "--n-train", "1",
                 "--n-test", "0", *SIZE, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert str(d / "obj_000012.ply") in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out" / "models").exists()  # refused before writing
    assert main(["synth", str(tmp_path / "nocs"), "--layout", "nocs", "--models", str(d)]) == 2
    assert "--models" in capsys.readouterr().err
    # another model under an id the dataset root already uses is refused, naming the file
    root, out, _ = user
    (tmp_path / "b").mkdir()
    other = broken(tmp_path / "b", user)
    info = json.loads((other / "models_info.json").read_text())
    info["4"]["diameter"] *= 1.01
    (other / "models_info.json").write_text(json.dumps(info))
    assert main(["synth", str(out), "--models", str(other), "--objects", "4", "--n-train", "1",
                 "--n-test", "0", *SIZE, "--quiet"]) == 2
    assert "models_info.json" in capsys.readouterr().err
