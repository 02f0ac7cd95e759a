"""Fault injection ("nothing silent"): every wrong input, interrupted run and overwrite gets a clear
answer. Each case runs the command as a user would: it exits 2 with a message that names the
culprit (file, key, value), and nothing is overwritten; a run folder is locked against a second
training; a damaged newest checkpoint is skipped, saying so. Last, a seeded property test: random
corruptions of a small BOP fixture either load exactly as before or raise an error that names
the corrupted file (the count per outcome class is printed and attached to the test report).

Fixtures: ``cli_dataset`` / ``interrupted_run`` (tests/cli/conftest.py, shared by the CLI tests),
the real-spec BOP fixture of tests/data/conftest.py, and the tiny regression task of the loop tests.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import warnings
from collections import Counter

import jax
import numpy as np
import pytest
from PIL import Image

from ssconv_jax.cli import main
from ssconv_jax.common.config import ConfigError
from ssconv_jax.common.filelock import LOCK_FILE, folder_lock, lock_holder
from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.readers.bop import BopDataset
from ssconv_jax.data.synth.nocs_scenes import NocsSynthConfig, generate_nocs_dataset
from ssconv_jax.metrics.instance_eval import bop_csv_name
from ssconv_jax.pipelines.driver import eval_folder
from ssconv_jax.pipelines.instance_run import BOP_METHOD, InstanceRunConfig
from ssconv_jax.pipelines.run_config import restore_run
from ssconv_jax.training.checkpoints import restore_checkpoint, save_checkpoint
from ssconv_jax.training.recorder import SKIPPED_DIR, RunRecorder
from ssconv_jax.training.state import init_train_state
from tests.cli.cli_helpers import TINY_SETS
from tests.data.conftest import write_bop_fixture
from tests.helpers import file_tree
from tests.training.tiny_regression import TASK, assert_trees_equal, batch_fn, config

# its module-scoped (or cached) runs and networks are built once: keep its tests on one worker
pytestmark = pytest.mark.xdist_group("cli_runs")

SCENE = os.path.join("test", "000048")  # the one scene of the BOP fixture


def stderr_lines(capsys) -> list[str]:
    """The stderr lines of the last command; never a traceback."""
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return err.splitlines()


def error_line(capsys, *culprits) -> str:
    """The one error line of the last command, which must name every ``culprits`` item."""
    lines = stderr_lines(capsys)
    errors = [ln for ln in lines if ": error: " in ln]
    assert len(errors) == 1 and lines[-1] == errors[0], lines
    for c in culprits:
        assert str(c) in errors[0], (c, errors[0])
    return errors[0]


@pytest.fixture
def bop(tmp_path):
    """The real-spec BOP fixture (2 objects, 2 images of 80 x 60, depth_scale 0.1)."""
    return write_bop_fixture(tmp_path / "lmo")


def train_argv(dataset, out, *sets):
    """``train`` on the BOP fixture's only split, for the cases that fail before training."""
    return (["train", "--dataset", str(dataset), "--objects", "1", "--out", str(out), "--quiet",
             "--set", "train_split=test"] + TINY_SETS + [a for s in sets for a in ("--set", s)])


# ----------------------------------------------------------------------------- run-level fields
@pytest.mark.parametrize("item, culprit", [
    ("augment_rot_deg=.nan", "InstanceRunConfig.augment_rot_deg: must be a finite number"),
    ("vote_weight=-.inf", "InstanceRunConfig.vote_weight: must be a finite number"),
    ("capacity_margin=0", "InstanceRunConfig.capacity_margin: must be >= 1"),
    ("eval_samples=-5", "InstanceRunConfig.eval_samples: must be an int >= 1"),
    ("n_model_points=0", "InstanceRunConfig.n_model_points: must be an int >= 1"),
    ("val_fraction=2", "InstanceRunConfig.val_fraction: must be in [0, 1)"),
    ("train.steps=abc", "InstanceRunConfig.train.steps: expected an int"),
    ("model.encoder.n_points=abc", "InstanceRunConfig.model.encoder.n_points: expected an int"),
    ("model.encoder.grid=0", "EncoderConfig.grid: must be an even number"),
])
def test_run_fields_are_refused_naming_the_field(item, culprit, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--out", str(out), "--set", item]) == 2
    error_line(capsys, culprit)
    assert not out.exists()  # refused before anything is written


def test_config_files_and_other_tasks_are_validated_the_same_way(tmp_path, capsys):
    cfg = tmp_path / "run.yaml"
    cfg.write_text("augment_rot_deg: .nan\n")
    assert main(["train", "--config", str(cfg), "--out", str(tmp_path / "r")]) == 2
    error_line(capsys, "InstanceRunConfig.augment_rot_deg")
    assert main(["train", "--task", "category", "--out", str(tmp_path / "r"), "--set",
                 "vote_weight=-.inf"]) == 2
    error_line(capsys, "CategoryRunConfig.vote_weight")
    with pytest.raises(ConfigError, match="InstanceRunConfig.augment_rot_deg: must be a finite"):
        InstanceRunConfig(augment_rot_deg=float("nan"))  # the constructor too: no NaN reaches JSON
    assert not (tmp_path / "r").exists()


# ----------------------------------------------------------------------------- data files
@pytest.fixture
def frame(bop, tmp_path):
    """The first frame of the BOP fixture as predict inputs, and a run folder that predict
    reads the task from (the inputs are checked before the network is loaded)."""
    sdir = os.path.join(bop, SCENE)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"meta": {"task": "instance"}}))
    return {"run": str(run), "camera": os.path.join(bop, "camera.json"),
            "rgb": os.path.join(sdir, "rgb", "000000.png"),
            "depth": os.path.join(sdir, "depth", "000000.png"),
            "mask": os.path.join(sdir, "mask_visib", "000000_000000.png")}


def predict_rgbd(f, **paths):
    p = {**f, **paths}
    return main(["predict", "--checkpoint", p["run"], "--rgb", p["rgb"], "--depth", p["depth"],
                 "--mask", p["mask"], "--camera", p["camera"]])


def test_predict_refuses_an_8bit_depth_image(frame, tmp_path, capsys):
    depth8 = tmp_path / "depth8.png"  # a depth visualisation: no millimetres in 8 bits
    Image.fromarray(np.full((60, 80), 70, np.uint8)).save(depth8)
    assert predict_rgbd(frame, depth=str(depth8)) == 2
    error_line(capsys, depth8, "8-bit depth image")


@pytest.mark.parametrize("key, value", [("fx", 0.0), ("fy", -1.0), ("cx", None)])
def test_predict_refuses_bad_intrinsics_naming_file_and_key(frame, tmp_path, capsys, key, value):
    cam = json.load(open(frame["camera"]))
    cam[key] = value
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(cam))
    assert predict_rgbd(frame, camera=str(path)) == 2
    error_line(capsys, path, f"camera: {key} must be")


@pytest.mark.parametrize("kind, array", [("depth", np.full((30, 40), 7000, np.uint16)),
                                         ("rgb", np.zeros((30, 40, 3), np.uint8)),
                                         ("mask", np.full((30, 40), 255, np.uint8))])
def test_predict_names_the_wrong_size_image(frame, tmp_path, capsys, kind, array):
    path = tmp_path / f"small_{kind}.png"
    Image.fromarray(array).save(path)
    assert predict_rgbd(frame, **{kind: str(path)}) == 2
    error_line(capsys, path, f"{kind} image size (30, 40)")


def _zero_fx(root):
    _edit_json(os.path.join(root, SCENE, "scene_camera.json"), lambda d: d["0"]["cam_K"].__setitem__(0, 0.0))


def _png(rel, array):
    return lambda root: Image.fromarray(array).save(os.path.join(root, SCENE, rel))


@pytest.mark.parametrize("edit, culprit, text", [
    (_zero_fx, "scene_camera.json", "image 0: cam_K: fx must be a finite number > 0, got 0.0"),
    (_png(os.path.join("depth", "000001.png"), np.full((60, 80), 70, np.uint8)),
     os.path.join("depth", "000001.png"), "8-bit depth image"),
    (_png(os.path.join("depth", "000000.png"), np.full((30, 40), 7000, np.uint16)),
     os.path.join("depth", "000000.png"), "depth image size (30, 40)"),
    (_png(os.path.join("rgb", "000001.png"), np.zeros((30, 40, 3), np.uint8)),
     os.path.join("rgb", "000001.png"), "rgb image size (30, 40)"),
], ids=["fx0", "depth8", "depth-size", "rgb-size"])
def test_train_names_the_bad_dataset_file(bop, tmp_path, capsys, edit, culprit, text):
    edit(bop)
    out = tmp_path / "run"
    assert main(train_argv(bop, out)) == 2
    error_line(capsys, os.path.join(bop, SCENE, culprit), text)
    assert not out.exists()  # the run folder it created for its lock is removed again


def _edit_json(path, fn):
    data = json.load(open(path))
    fn(data)
    with open(path, "w") as fh:
        json.dump(data, fh)


# ----------------------------------------------------------------------------- writers
SYNTH = ["--n-train", "0", "--n-test", "0", "--width", "64", "--height", "48", "--quiet"]


def test_synth_into_an_existing_root_merges_or_refuses(tmp_path, capsys):
    root = tmp_path / "bop"
    assert main(["synth", str(root), "--objects", "2"] + SYNTH) == 0
    first = file_tree(root / "models")
    assert main(["synth", str(root), "--objects", "5"] + SYNTH) == 0
    info_path = root / "models" / "models_info.json"
    info = json.loads(info_path.read_text())
    assert sorted(info) == ["2", "5"]  # object 2 is kept: its scenes stay readable
    assert file_tree(root / "models")["obj_000002.ply"] == first["obj_000002.ply"]
    capsys.readouterr()
    # an id that would change meaning is refused before anything is written
    info["5"]["diameter"] = 1.0
    info_path.write_text(json.dumps(info))
    before = file_tree(root)
    assert main(["synth", str(root), "--objects", "5"] + SYNTH) == 2
    error_line(capsys, info_path, "object 5 is already another object")
    # so is another camera (the frames written earlier would be described wrongly)
    assert main(["synth", str(root), "--objects", "2"] + SYNTH[:4] + ["--width", "32", "--height",
                                                                      "48", "--quiet"]) == 2
    error_line(capsys, root / "camera.json", "width 64 -> 32")
    assert file_tree(root) == before


def test_nocs_synth_refuses_to_change_a_model_of_an_earlier_run(tmp_path):
    cfg = NocsSynthConfig(train_models=1, test_models=1)
    generate_nocs_dataset(tmp_path, 0, 0, 1, seed=0, config=cfg, progress=False)
    before = file_tree(tmp_path / "obj_models")
    with pytest.raises(DatasetFormatError, match=r"bottle_train_00\.obj: the dataset root holds "
                                                 r"another model"):
        generate_nocs_dataset(tmp_path, 0, 0, 1, seed=1, config=cfg, progress=False)
    assert file_tree(tmp_path / "obj_models") == before
    generate_nocs_dataset(tmp_path, 0, 0, 1, seed=0, config=cfg, progress=False)  # the same: fine
    info = json.loads((tmp_path / "synth_info.json").read_text())
    assert [r["seed"] for r in info["earlier_runs"]] == [0]  # the earlier run's record is kept


def copy_run(run, tmp_path, name="run") -> str:
    dest = tmp_path / name
    shutil.copytree(run, dest)
    return str(dest)


def test_evaluate_refuses_to_overwrite_results(interrupted_run, tmp_path, capsys):
    run = copy_run(interrupted_run["run"], tmp_path)
    meta = json.loads((tmp_path / "run" / "config.json").read_text())["meta"]["run"]
    folder = eval_folder(run, meta["dataset"], meta["test_split"])  # where evaluate writes
    (folder / "results.json").write_text("earlier results\n")
    assert main(["evaluate", "--checkpoint", run, "--which", "latest", "--quiet"]) == 2
    error_line(capsys, folder / "results.json", "--overwrite")
    assert (folder / "results.json").read_text() == "earlier results\n"
    out = tmp_path / "elsewhere"
    out.mkdir()
    csv = out / bop_csv_name(BOP_METHOD, meta["dataset"], meta["test_split"])
    csv.write_text("earlier csv\n")
    assert main(["evaluate", "--checkpoint", run, "--which", "latest", "--out", str(out)]) == 2
    error_line(capsys, csv)
    assert csv.read_text() == "earlier csv\n"


def test_predict_refuses_a_cloud_in_millimetres(interrupted_run, cli_dataset, tmp_path, capsys):
    sample = BopDataset(cli_dataset, "test")[0]
    cloud = tmp_path / "mm.npy"
    np.save(cloud, sample.points * 1000.0)  # millimetres, given without --units mm
    run = str(interrupted_run["run"])
    assert main(["predict", "--checkpoint", run, "--which", "latest", "--cloud", str(cloud)]) == 2
    error_line(capsys, "outside the network's grid", "--units mm")
    assert main(["predict", "--checkpoint", run, "--which", "latest", "--cloud", str(cloud),
                 "--units", "mm"]) == 0
    out = json.loads(capsys.readouterr().out)  # the same cloud in metres: every point in the grid
    assert out["n_points_dropped"] == 0 and np.all(np.isfinite(out["t_m"]))


# ----------------------------------------------------------------------------- runs
def test_a_second_train_into_the_same_folder_refuses(bop, tmp_path, capsys):
    out = tmp_path / "run"
    holder = subprocess.Popen(  # a first process that holds the folder's lock
        [sys.executable, "-c", "import sys, time; from ssconv_jax.common.filelock import folder_lock; "
         "lock = folder_lock(sys.argv[1]); lock.__enter__(); print('locked', flush=True); "
         "time.sleep(60)", str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert main(train_argv(bop, out)) == 2
        error_line(capsys, out, f"pid {holder.pid}", "is training into this run folder")
        assert sorted(os.listdir(out)) == [LOCK_FILE]  # the second wrote nothing
    finally:
        holder.send_signal(signal.SIGKILL)  # killed: it cannot release its lock
        holder.wait()
    assert lock_holder(out)["pid"] == holder.pid  # the dead holder's lock file stays ...
    with pytest.warns(UserWarning, match=f"took over the lock of pid {holder.pid}"), folder_lock(out):
        assert lock_holder(out)["pid"] == os.getpid()  # ... and is taken over, saying so
    assert not (out / LOCK_FILE).exists()


def test_a_run_that_died_before_its_first_checkpoint_is_not_resumed(interrupted_run, bop, tmp_path,
                                                                    capsys):
    run = copy_run(interrupted_run["run"], tmp_path)
    shutil.rmtree(os.path.join(run, "checkpoints"))  # as if it had died before saving any
    os.remove(os.path.join(bop, "models", "models_info.json"))
    before = file_tree(run)
    # other settings (a fresh folder would take them) and a dataset that does not load: the error
    # is about the given dataset, so the saved config did not stand in for the given one
    argv = train_argv(bop, run, "train.lr=0.002")
    assert main(argv) == 2
    lines = stderr_lines(capsys)
    assert len(lines) == 2 and lines[0].startswith("ssconv-jax train: warning: "), lines
    assert "that run saved no checkpoint; starting afresh with the given settings" in lines[0]
    # the given dataset root is named, with the file a BOP root lacks
    assert "error: " in lines[1] and f"{bop}: neither a BOP dataset" in lines[1]
    assert "models/models_info.json" in lines[1]
    assert file_tree(run) == before


def test_a_saved_config_is_validated_naming_config_json(interrupted_run, tmp_path, capsys):
    run = copy_run(interrupted_run["run"], tmp_path)
    path = os.path.join(run, "config.json")
    _edit_json(path, lambda d: d["meta"]["run"].update(capacity_margin=0.0))
    argv = list(interrupted_run["argv"])
    argv[argv.index("--out") + 1] = run
    assert main(argv) == 2
    error_line(capsys, path, "InstanceRunConfig.capacity_margin: must be >= 1")


def _corrupt_step(step_dir):
    """Flip a byte in every data file of one orbax step (tensorstore's checksums catch it)."""
    for d, _, files in os.walk(step_dir):
        if os.path.basename(d) == "d":
            for f in files:
                p = os.path.join(d, f)
                data = bytearray(open(p, "rb").read())
                data[len(data) // 2] ^= 0xFF
                open(p, "wb").write(bytes(data))


def test_a_damaged_newest_checkpoint_is_skipped_saying_so(tmp_path):
    """evaluate --which latest (restore_run -> restore_checkpoint) and resume (train ->
    RunRecorder.open) both fall back to the newest step that restores; tested on those two
    calls, so that no train step has to be compiled."""
    cfg = config(tmp_path / "run", steps=4, checkpoint_every=1, keep_checkpoints=3, eval_every=0)
    state = init_train_state(TASK, cfg, batch_fn(0))
    for step in (1, 2, 3):
        save_checkpoint(tmp_path / "run" / "checkpoints", state.replace(step=state.step + step))
    _corrupt_step(tmp_path / "run" / "checkpoints" / "3")
    with pytest.warns(UserWarning, match=r"checkpoint step 3 \(ValueError: DATA_LOSS.*\) does not "
                                         r"restore; skipped, using step 2"):
        assert int(restore_checkpoint(tmp_path / "run")["step"]) == 2
    rec = RunRecorder(cfg, TASK, jax.sharding.SingleDeviceSharding(jax.devices()[0]))
    try:
        with pytest.warns(UserWarning, match=f"using step 2; moved to {SKIPPED_DIR}/3"):
            resumed = rec.open(state, resume=True, meta={"task": "tiny"})
        assert int(resumed.step) == 2 and rec.last_saved == 2
        assert rec.save(resumed.replace(step=resumed.step + 1))  # step 3 can be saved again
    finally:
        rec.close()
    assert (tmp_path / "run" / SKIPPED_DIR / "3").is_dir()  # kept, not deleted
    assert int(restore_checkpoint(tmp_path / "run")["step"]) == 3
    # evaluate --which best: a best checkpoint that does not restore falls back to the latest
    save_checkpoint(tmp_path / "run" / "best", state.replace(step=state.step + 1))
    _corrupt_step(tmp_path / "run" / "best" / "1")
    with pytest.warns(UserWarning, match="no checkpoint restores .*; using the latest checkpoint"):
        _, variables = restore_run(tmp_path / "run", "tiny", "best")
    assert_trees_equal(variables["params"], state.params)


def test_no_restorable_checkpoint_is_one_line(interrupted_run, tmp_path, capsys):
    run = copy_run(interrupted_run["run"], tmp_path)
    for step in os.listdir(os.path.join(run, "checkpoints")):
        _corrupt_step(os.path.join(run, "checkpoints", step))
    before = file_tree(run)
    assert main(["evaluate", "--checkpoint", run, "--which", "latest", "--quiet"]) == 2
    error_line(capsys, os.path.join(run, "checkpoints"), "no checkpoint restores (step ")
    argv = list(interrupted_run["argv"])
    argv[argv.index("--out") + 1] = run
    assert main(argv) == 2
    error_line(capsys, "no checkpoint restores")
    assert file_tree(run) == before


# ----------------------------------------------------------------------------- property test
#: files of the BOP fixture that ``BopDataset(root, "test")`` and its samples read (mask_visib:
#: the default mask); the others (camera.json, scene_gt_info.json, mask/) it must not need
USED_PREFIXES = ("models", os.path.join(SCENE, "scene_gt.json"), os.path.join(SCENE, "scene_camera.json"),
                 os.path.join(SCENE, "rgb"), os.path.join(SCENE, "depth"), os.path.join(SCENE, "mask_visib"))
KINDS = ("truncate_json", "flip_png", "missing", "dtype", "size")
N_CASES = 60
GOOD = ("equal (nothing used was touched)", "equal (value-preserving change)", "error naming the file")


def load_all(root):
    """Every sample of the fixture's test split as plain arrays (what a training would see)."""
    out = []
    for s in BopDataset(root, "test"):
        out.append((s.points, s.rgb, s.pixels, s.R, s.t, s.K, s.model_points, s.obj_id, s.diameter,
                    s.symmetric, s.scene_id, s.im_id, s.gt_id))
    return out


def same(a, b) -> bool:
    return len(a) == len(b) and all(
        all(np.array_equal(x, y) for x, y in zip(sa, sb, strict=True)) for sa, sb in zip(a, b, strict=True))


def corrupt(root, rng, kind) -> tuple[str, bool]:
    """Apply one corruption of ``kind`` to a file of ``root`` chosen by ``rng``; returns (the
    file, whether its values are unchanged by construction)."""
    files = sorted(os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs)
    pngs = [f for f in files if f.endswith(".png")]
    pool = {"truncate_json": [f for f in files if f.endswith(".json")], "missing": files}.get(kind, pngs)
    rel = pool[int(rng.integers(len(pool)))]
    path = os.path.join(root, rel)
    data = open(path, "rb").read()
    if kind == "truncate_json":
        open(path, "wb").write(data[:int(rng.integers(1, len(data)))])
        return rel, False
    if kind == "flip_png":
        buf = bytearray(data)
        for pos in rng.integers(0, len(buf), size=int(rng.integers(1, 4))):
            buf[pos] ^= int(rng.integers(1, 256))
        open(path, "wb").write(bytes(buf))
        return rel, False
    if kind == "missing":
        os.remove(path)
        return rel, False
    arr = np.array(Image.open(path))
    if kind == "size":
        h, w = arr.shape[:2]
        shape = (h - int(rng.integers(1, 10)), w + int(rng.integers(-5, 6))) + arr.shape[2:]
        Image.fromarray(np.resize(arr, shape)).save(path)
        return rel, False
    # dtype: a value-preserving re-encoding where one exists, else one the reader must refuse
    folder = os.path.basename(os.path.dirname(rel))
    if folder in ("mask", "mask_visib"):  # 1-bit, or 16-bit with the same 0 / 255 values
        options = [(arr > 127, True), (arr.astype(np.uint16), True)]
    elif folder == "rgb":  # an opaque alpha channel, or 16-bit grey (would wrap around)
        alpha = np.full(arr.shape[:2] + (1,), 255, np.uint8)
        options = [(np.concatenate([arr, alpha], 2), True),
                   (arr[..., 0].astype(np.uint16) * 256, False)]
    else:  # depth: 8 bits (cannot hold mm), or 3 channels
        low = (arr // 256).astype(np.uint8)
        options = [(low, False), (np.repeat(low[..., None], 3, 2), False)]
    new, preserving = options[int(rng.integers(len(options)))]
    Image.fromarray(new).save(path)
    return rel, preserving


def outcome(root, rel, preserving, baseline) -> tuple[str, str]:
    """(class, detail) of loading ``root`` after corrupting ``rel``."""
    used = rel.startswith(USED_PREFIXES)
    try:
        loaded = load_all(root)
    except DatasetFormatError as exc:
        if os.path.join(root, rel) in str(exc):
            return "error naming the file", str(exc)
        return "FAIL: error not naming the corrupted file", str(exc)
    except Exception as exc:  # noqa: BLE001 - any other exception is a finding
        return "FAIL: not a DatasetFormatError", f"{type(exc).__name__}: {exc}"
    if not same(loaded, baseline):
        return "FAIL: loaded different data silently", rel
    if not used:
        return "equal (nothing used was touched)", rel
    return ("equal (value-preserving change)" if preserving else "FAIL: unchanged after a "
            "corruption of a used file (the corruption did nothing?)"), rel


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    root = write_bop_fixture(tmp_path_factory.mktemp("pristine") / "lmo")
    return root, load_all(root)


def run_cases(pristine, tmp_path, n: int, seed: int = 17):
    root0, baseline = pristine
    counts, failures = Counter(), []
    for case in range(n):
        rng = np.random.default_rng([seed, case])
        kind = KINDS[case % len(KINDS)]
        # the copy keeps the dataset's folder name: it selects bop_toolkit's per-dataset rules
        root = shutil.copytree(root0, tmp_path / f"case{case}" / os.path.basename(root0))
        rel, preserving = corrupt(root, rng, kind)
        cls, detail = outcome(root, rel, preserving, baseline)
        counts[f"{kind}: {cls}"] += 1
        counts[cls] += 1
        if cls.startswith("FAIL"):
            failures.append(f"case {case} ({kind} {rel}): {cls}: {detail}")
    return counts, failures


def test_random_corruptions_never_load_silently(pristine, tmp_path, record_property):
    counts, failures = run_cases(pristine, tmp_path, N_CASES)
    summary = {k: counts[k] for k in sorted(counts)}
    record_property("corruption_outcomes", summary)
    print(f"\n{N_CASES} corruptions of the BOP fixture: " + json.dumps(summary, indent=1))
    assert not failures, "\n".join(failures) + f"\noutcomes: {summary}"
    assert sum(counts[c] for c in GOOD) == N_CASES
    # both sides of the property were exercised (otherwise the test would prove nothing)
    assert counts["error naming the file"] >= N_CASES // 2 and counts[GOOD[0]] >= 3, summary


def test_the_corruption_check_can_fail(pristine, tmp_path):
    """A valid but different depth image must be classified as a silent change."""
    root0, baseline = pristine
    root = shutil.copytree(root0, tmp_path / "changed" / os.path.basename(root0))
    rel = os.path.join(SCENE, "depth", "000000.png")
    depth = np.array(Image.open(os.path.join(root, rel)))
    Image.fromarray((depth + 10).astype(np.uint16)).save(os.path.join(root, rel))
    assert outcome(root, rel, False, baseline)[0] == "FAIL: loaded different data silently"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the classifier itself warns about nothing
        assert outcome(root0, "camera.json", False, baseline)[0] == GOOD[0]
