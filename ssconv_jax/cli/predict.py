"""``ssconv-jax predict``: the pose of one segmented cloud / RGB-D frame + mask, or of every
object of a BOP split or a folder of frames (one compilation, a BOP CSV, a poses JSON and,
with ``--viz``, overlay pictures); with a category run, pose and size of every mask of a
folder of frames (NOCS result dicts); with a tracking run and ``--init``, one object tracked
through a folder of frames. ``--checkpoint`` is a run folder or its exported file
(``ssconv-jax export``)."""

from __future__ import annotations

import argparse
import json
import sys

from ssconv_jax.cli.args import add_command, add_quiet, object_ids
from ssconv_jax.cli.errors import UsageError

__all__ = ["add_predict_parser", "run_predict_cmd"]

#: the flags of the one-object mode and of the many-objects mode (a mix is refused)
_ONE = ("cloud", "depth", "mask", "rgb", "camera", "obj_id", "mask_value")
_MANY = ("dataset", "split", "frames", "viz", "models", "objects", "batch_size", "init", "refine")
#: the many-objects flags a tracked sequence does not take
_NOT_TRACKING = ("dataset", "split", "models", "objects", "batch_size", "n_iter", "refine", "views")


#: ``--checkpoint demo``: the weights of ``ssconv-jax demo`` (instance, preset cpu) that ship
#: with the package, so its objects can be posed without training
DEMO_CHECKPOINT = "demo"


def _flag(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def run_predict_cmd(args: argparse.Namespace) -> int:
    from ssconv_jax.cli.tasks import run_spec

    many = args.dataset is not None or args.frames is not None
    given = [d for d in (_ONE if many else _MANY) if getattr(args, d) not in (None, False)]
    if given:
        other = "--dataset / --frames" if many else "--cloud / --depth"
        raise UsageError(f"{_flag(given[0])} does not go with {other}")
    if many and args.dataset is not None and args.frames is not None:
        raise UsageError("give --dataset (a BOP split) or --frames (a folder), not both")
    if args.checkpoint == DEMO_CHECKPOINT:  # the committed weights of the instance cpu demo
        from ssconv_jax.pipelines.presets import instance_cpu_weights

        args.checkpoint = str(instance_cpu_weights())
    spec = run_spec(args.checkpoint)
    if args.task is not None and args.task != spec.name:
        raise UsageError(f"--task {args.task}: --checkpoint {args.checkpoint} is a {spec.name!r} run")
    if spec.track is not None or args.init is not None:
        return _track(spec, args)
    if many:
        return _predict_many(spec, args)
    return _predict_one(spec, args)


def _views_option(fn, spec, args) -> dict:
    """``--views`` as the keyword of ``fn`` (refused where the task has no view consensus)."""
    from ssconv_jax.cli.tasks import accepts

    if args.views is None:
        return {}
    if not accepts(fn, "views"):
        raise UsageError(f"--views does not apply to {spec.name} runs ({args.checkpoint})")
    return {"views": args.views == "consensus"}


def _predict_many(spec, args) -> int:
    if spec.predict_many is None:
        raise UsageError(f"--checkpoint {args.checkpoint}: a {spec.name!r} run has no predict over "
                         "a split or folder")
    if not args.out:
        raise UsageError("--out: give the folder for the BOP CSV and poses.json")
    from ssconv_jax.cli.tasks import accepts

    extra = _views_option(spec.predict_many, spec, args)
    if args.refine is not None:
        if not accepts(spec.predict_many, "refine"):
            raise UsageError(f"--refine does not apply to {spec.name} runs ({args.checkpoint})")
        extra["refine"] = args.refine == "icp"
    report = spec.predict_many(args.checkpoint, dataset=args.dataset, split=args.split,
                               frames=args.frames, out_dir=args.out, objects=args.objects,
                               batch_size=args.batch_size or 16, n_iter=args.n_iter,
                               which=args.which or "best", viz_dir=args.viz, models=args.models,
                               progress=not args.quiet, overwrite=args.overwrite, **extra)
    print(report.text)
    return 0


def _track(spec, args) -> int:
    if spec.track is None:
        raise UsageError(f"--init: a {spec.name!r} run does not track; --init goes with a "
                         "tracking run")
    if args.init is None:
        raise UsageError("--init: a tracking run needs the object's pose in the first frame "
                         "(pose.json: R, t_m, size_m, class_id)")
    if args.frames is None:
        raise UsageError("--frames: give the folder of the RGB-D sequence to track")
    given = [d for d in _NOT_TRACKING if getattr(args, d) is not None]
    if given:
        raise UsageError(f"{_flag(given[0])} does not go with --init (a tracked sequence)")
    if not args.out:
        raise UsageError("--out: give the folder for track.json")
    report = spec.track(args.checkpoint, frames=args.frames, init=args.init, out_dir=args.out,
                        which=args.which or "latest", viz_dir=args.viz, progress=not args.quiet,
                        overwrite=args.overwrite)
    print(report.text)
    return 0


def _predict_one(spec, args) -> int:
    from ssconv_jax.data.io.inputs import cloud_from_rgbd, load_cloud, write_pose_json

    if not args.cloud and not (args.depth and args.mask and args.camera):
        raise UsageError("give --cloud, or --depth, --mask and --camera (and optionally --rgb); "
                         "or --dataset / --frames for many objects")
    if spec.predict is None:
        raise UsageError(f"--checkpoint {args.checkpoint}: a {spec.name!r} run has no predict")
    if args.cloud:
        points, rgb = load_cloud(args.cloud, units=args.units)
    else:
        points, rgb = cloud_from_rgbd(args.rgb, args.depth, args.mask, args.camera,
                                      mask_value=args.mask_value)
    out = spec.predict(args.checkpoint, points, rgb, args.obj_id, args.n_iter, args.which or "best",
                       **_views_option(spec.predict, spec, args))
    extra = {"obj_id": out["obj_id"], "n_points_in": out["n_points_in"], "time_s": out["time_s"],
             "stage1": {"R": out["R1"].tolist(), "t_m": out["t1"].tolist()},
             "checkpoint": str(args.checkpoint)}
    if "n_dropped" in out:  # sampled points outside the network's grid (they did not vote)
        extra["n_points_dropped"] = out["n_dropped"]
    if args.out:
        write_pose_json(args.out, out["R"], out["t"], extra)
        print(f"pose written to {args.out}")
    else:
        json.dump({"R": out["R"].tolist(), "t_m": out["t"].tolist(), **extra}, sys.stdout, indent=2)
        print()
    return 0


def add_predict_parser(sub) -> argparse.ArgumentParser:
    """Register ``predict`` on an argparse subparsers object."""
    p = add_command(
        sub, "predict", func=run_predict_cmd,
        help="poses of one segmented cloud / RGB-D frame, or of a BOP split or frames folder",
        description="One object: from a segmented point cloud, or from a depth image, an\n"
                    "instance mask and the camera intrinsics; writes or prints a pose JSON (R, t\n"
                    "in metres, and the first stage's pose).\n"
                    "Many objects (no ground truth needed): every annotated object of a BOP split\n"
                    "(--dataset, --split; ids and masks from scene_gt.json / mask_visib), or every\n"
                    "mask of a frames folder (--frames DIR: DIR/camera.json, DIR/rgb/<frame>.png,\n"
                    "DIR/depth/<frame>.png, DIR/mask/<frame>_<obj_id>.png); the network compiles\n"
                    "once; --out DIR receives <method>_<dataset>-<split>.csv (BOP) and poses.json;\n"
                    "--viz DIR one picture per image: the posed model shaded (orange), its axes\n"
                    "(x red, y green, z blue) and the ground truth's outline (cyan) where known.\n"
                    "Category run (--frames DIR, mask/<frame>_<class_id>.png, NOCS class ids):\n"
                    "class, R, t, size (m) per mask into --out DIR/poses.json and the NOCS result\n"
                    "dicts DIR/predictions/results_frames_<folder>_<frame>.npz; --viz: boxes.\n"
                    "Tracking run (--frames DIR --init pose.json: R, t_m, size_m, class_id of the\n"
                    "object in the first frame): the object tracked frame by frame (masks\n"
                    "optional: without one, the points inside the previous box, enlarged) into\n"
                    "--out DIR/track.json, with the FPS; --viz: its box per frame.\n"
                    "--checkpoint takes a run folder or its file from `ssconv-jax export`.",
        examples="  ssconv-jax predict --checkpoint runs/lm --cloud obj.ply --obj-id 5\n"
                 "  ssconv-jax predict --checkpoint runs/lm --depth d.png --mask m.png --rgb c.png "
                 "--camera camera.json --obj-id 5 --out pose.json\n"
                 "  ssconv-jax predict --checkpoint runs/lm --dataset data/lm --split test "
                 "--out pred/ --viz pred/viz\n"
                 "  ssconv-jax predict --checkpoint lm.msgpack --frames my_frames --out pred/ "
                 "--viz pred/viz --models data/lm/models\n"
                 "  ssconv-jax predict --checkpoint runs/cat --frames my_frames --out pred/ "
                 "--viz pred/viz\n"
                 "  ssconv-jax predict --checkpoint runs/trk --frames my_video --init pose.json "
                 "--out track/ --viz track/viz\n")
    p.add_argument("--checkpoint", required=True,
                   help="run folder of `ssconv-jax train`, or its exported file (`ssconv-jax "
                        "export`), or `demo`: the shipped weights of `ssconv-jax demo` (instance, "
                        "preset cpu: can 2, camera 4, duck 8, stapler 11 of `ssconv-jax synth`)")
    p.add_argument("--task", choices=("instance", "category", "tracking"), default=None,
                   help="check that --checkpoint is a run of this task (default: any)")
    one = p.add_argument_group("one object")
    one.add_argument("--cloud", help=".npy/.npz/.ply/.xyz/.txt cloud (camera frame)")
    one.add_argument("--units", choices=("m", "mm"), default="m", help="units of --cloud (default m)")
    one.add_argument("--rgb", help="colour image (optional with --depth)")
    one.add_argument("--depth", help="depth image (PNG, units of camera.json's depth_scale)")
    one.add_argument("--mask", help="instance mask image (non-zero, or --mask-value, is the object)")
    one.add_argument("--mask-value", type=int, default=None, help="instance id in --mask")
    one.add_argument("--camera", help="camera.json (fx, fy, cx, cy, depth_scale)")
    one.add_argument("--obj-id", type=int, default=None,
                     help="object id (may be left out when the run has one object)")
    many = p.add_argument_group("many objects")
    many.add_argument("--dataset", help="BOP dataset root: pose every annotated object of --split")
    many.add_argument("--split", help="split folder of --dataset (default: the run's test split)")
    many.add_argument("--frames", help="folder of RGB-D frames and masks (layout above)")
    many.add_argument("--objects", type=object_ids, metavar="IDS",
                      help="comma-separated object ids to pose (default: all the run knows)")
    many.add_argument("--batch-size", type=int, default=None,
                      help="objects per network call, one compiled shape (default 16)")
    many.add_argument("--viz", metavar="DIR", help="write overlay PNGs into DIR")
    many.add_argument("--models", metavar="DIR",
                      help="BOP models folder (obj_<id:06d>.ply, mm) for --viz and ICP (default: "
                           "the dataset's, else the run's dataset's)")
    many.add_argument("--refine", choices=("icp", "none"), default=None,
                      help="instance: refine the network's poses by ICP against the --models "
                           "meshes, or not (default: the run's config)")
    many.add_argument("--overwrite", action="store_true",
                      help="replace the CSV / poses.json of an earlier call in --out")
    many.add_argument("--init", metavar="POSE_JSON",
                      help="tracking run: the object's pose in the first frame of --frames "
                           "(R, t_m, size_m, class_id)")
    add_quiet(many)
    p.add_argument("--n-iter", type=int, default=None,
                   help="refinement passes (default: the run's config)")
    p.add_argument("--views", choices=("consensus", "none"), default=None,
                   help="instance: the consensus of the network on turned copies of each cloud, "
                        "or one pass (default: the run's config, consensus in the cpu demo preset)")
    p.add_argument("--which", choices=("best", "latest"), default=None,
                   help="checkpoint of a run folder to use (default best; tracking: latest)")
    p.add_argument("--out", help="one object: pose JSON to write (default: print); many: the "
                                 "output folder (required)")
    return p
