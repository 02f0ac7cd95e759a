"""``ssconv-jax demo | train | evaluate | predict``.

``--task instance`` (default; LineMOD-style, :mod:`ssconv_jax.pipelines.instance_run`),
``--task category`` (NOCS pose + size) or ``--task tracking``
(:mod:`ssconv_jax.pipelines.category_run`); ``evaluate`` reads the task from the run folder.
Thin argparse wrappers; heavy imports happen inside the command functions so that
``ssconv-jax --help`` stays fast.
"""

from __future__ import annotations

import json
import sys

from ssconv_jax.cli.synth import _ids


def _names(kind: str):
    if kind == "linemod":
        from ssconv_jax.data.readers.linemod_meta import LINEMOD_NAMES

        return LINEMOD_NAMES
    if kind == "synthetic":
        from ssconv_jax.data.synth.meshes import object_library

        return {k: v.name for k, v in object_library().items()}
    return {}


def _print_eval(res, title: str) -> None:
    tp = res.throughput
    print(f"\n{title}: {len(res.rows)} samples, mean ADD(-S) accuracy {100 * res.mean_accuracy:.1f} %")
    print(res.table)
    if tp.get("samples_per_s"):
        print(f"inference: {tp['samples_per_s']:.1f} samples/s after the first batch "
              f"(first batch incl. compilation {tp['first_batch_s']:.1f} s)")


TASKS = ("instance", "category", "tracking")


def _print_category(out, title: str) -> None:
    ev = out["summary"]
    print(f"\n{title}: {ev['n_instances']} instances in {ev['n_images']} images (ground-truth "
          f"masks and classes as detections), {ev['instances_per_second']:.1f} instances/s")
    print("mAP (%), exact oriented-box 3D IoU:")
    print(out["table"])
    print("\nthe same predictions with the legacy NOCS IoU (its axis bug; for comparison with "
          "published tables only):")
    print(out["legacy_table"])


def _print_tracking(out, title: str) -> None:
    s = out["summary"]
    print(f"\n{title}: {s['tracks']} tracks over {s['frames']} timed frames")
    print(out["table"])
    print(f"speed: {s['fps']:.1f} frames/s ({s['objects_per_second']:.1f} objects/s; crop + "
          "network + compose, all objects of a frame in one batch, first call excluded)")


def _print_times(s) -> None:
    sec = s["seconds"]
    print(f"time: data {sec['data']:.0f} s, training {sec['train']:.0f} s, evaluation "
          f"{sec['eval']:.0f} s, total {sec['total'] / 60:.1f} min")
    print(f"run folder: {s['run_dir']}")


def run_demo_cmd(args) -> int:
    if args.task != "instance":
        from ssconv_jax.pipelines.category_run import run_demo_category, run_demo_tracking

        demo = run_demo_category if args.task == "category" else run_demo_tracking
        out = demo(args.out or f"ssconv_demo_{args.task}", progress=not args.quiet,
                   overrides=args.set)
        if args.task == "category":
            _print_category({**out, "summary": out["summary"]["evaluation"]},
                            "held-out synthetic scenes (unseen shapes)")
        else:
            _print_tracking({**out, "summary": out["summary"]["evaluation"]},
                            "held-out synthetic videos (unseen shapes, 6-PACK protocol)")
        _print_times(out["summary"])
        return 0
    from ssconv_jax.pipelines.instance_run import run_demo

    out = run_demo(args.out or "ssconv_demo", args.preset, progress=not args.quiet,
                   overrides=args.set)
    s = out["summary"]
    _print_eval(out["result"], "held-out synthetic test frames")
    eq = s["equivariance"]
    print(f"equivariance of the trained network under the 23 non-identity grid rotations of the "
          f"input: max |R_Q - Q R| = {eq['R_abs']:.1e}, max |t_Q - Q t| = {eq['trans_mm']:.2e} mm")
    sec = s["seconds"]
    print(f"time: data {sec['data']:.0f} s, training {sec['train']:.0f} s, evaluation "
          f"{sec['eval']:.0f} s, total {sec['total'] / 60:.1f} min")
    print(f"run folder: {s['run_dir']} (checkpoints, training.png, log.jsonl, results.json)")
    return 0


def run_train_cmd(args) -> int:
    from ssconv_jax.pipelines.run_config import apply_overrides

    if args.task == "instance":
        from ssconv_jax.pipelines.instance_run import InstanceRunConfig as cls
        from ssconv_jax.pipelines.instance_run import train_instance as fit
    else:
        from ssconv_jax.pipelines import category_run as cr

        cls, fit = ((cr.CategoryRunConfig, cr.train_category) if args.task == "category"
                    else (cr.TrackingRunConfig, cr.train_tracking))
    cfg = cls.load(args.config) if args.config else cls()
    if args.dataset:
        cfg.dataset = args.dataset
    if args.objects:
        if args.task == "instance":
            cfg.objects = args.objects
        else:
            cfg.classes = args.objects
    cfg = apply_overrides(cfg, args.set)
    out = fit(cfg, args.out, resume=not args.no_resume, progress=not args.quiet)
    s = out["summary"]
    print(f"trained {s['steps']} steps in {s['train_seconds']:.0f} s; best "
          f"{s.get('best_metric')} = {s.get('best_value')} (step {s.get('best_step')})")
    print(f"run folder: {args.out}")
    return 0


def run_evaluate_cmd(args) -> int:
    from ssconv_jax.training.trainer import load_run_config

    try:
        task = load_run_config(args.checkpoint)[1].get("task", "instance")
    except FileNotFoundError:
        task = "instance"  # evaluate_instance names the missing run folder
    if task == "category":
        from ssconv_jax.pipelines.category_run import evaluate_category

        out = evaluate_category(args.checkpoint, args.dataset, args.split, args.n_iter, args.out,
                                progress=not args.quiet, which=args.which, iou_method=args.iou)
        _print_category({**out, "legacy_table": out["legacy"].table()},
                        f"{args.dataset or 'run dataset'} / {args.split or 'test subset'}")
        return 0
    if task == "tracking":
        from ssconv_jax.pipelines.category_run import evaluate_tracking

        out = evaluate_tracking(args.checkpoint, args.dataset, args.split, args.out,
                                progress=not args.quiet, which=args.which)
        _print_tracking(out, f"{args.dataset or 'run dataset'} / {args.split or 'test subset'}")
        return 0
    from ssconv_jax.pipelines.instance_run import evaluate_instance

    res = evaluate_instance(args.checkpoint, args.dataset, args.split, args.objects, args.n_iter,
                            args.out, progress=not args.quiet, which=args.which,
                            names=_names(args.names))
    _print_eval(res, f"{args.dataset or 'run dataset'} / {args.split or 'test split'}")
    return 0


def run_predict_cmd(args) -> int:
    from ssconv_jax.data.io.inputs import cloud_from_rgbd, load_cloud, write_pose_json
    from ssconv_jax.pipelines.instance_run import predict_instance

    if args.cloud:
        points, rgb = load_cloud(args.cloud, units=args.units)
    else:
        if not (args.depth and args.mask and args.camera):
            raise SystemExit("predict: give --cloud, or --depth, --mask and --camera (and --rgb)")
        points, rgb = cloud_from_rgbd(args.rgb, args.depth, args.mask, args.camera,
                                      mask_value=args.mask_value)
    out = predict_instance(args.checkpoint, points, rgb, args.obj_id, args.n_iter, args.which)
    extra = {"obj_id": out["obj_id"], "n_points_in": out["n_points_in"], "time_s": out["time_s"],
             "stage1": {"R": out["R1"].tolist(), "t_m": out["t1"].tolist()},
             "checkpoint": str(args.checkpoint)}
    if args.out:
        write_pose_json(args.out, out["R"], out["t"], extra)
        print(f"pose written to {args.out}")
    else:
        json.dump({"R": out["R"].tolist(), "t_m": out["t"].tolist(), **extra}, sys.stdout, indent=2)
        print()
    return 0


def add_instance_parsers(sub) -> None:
    """Register demo, train, evaluate and predict on an argparse subparsers object."""
    p = sub.add_parser("demo", help="synthetic data -> train -> evaluate (instance, category, tracking)",
                       description="Generate a synthetic dataset if absent, train, evaluate on "
                       "held-out data and print the table. --task instance: LineMOD-style objects, "
                       "ADD(-S) per object (presets cpu <= 15 min on 2 cores, gpu); --task "
                       "category: NOCS-style scenes, mAP at IoU25/50/75 and n deg m cm; --task "
                       "tracking: NOCS-style videos, 6-PACK tracking metrics and FPS (both CPU "
                       "sized).")
    p.add_argument("--task", choices=TASKS, default="instance")
    p.add_argument("--out", default=None,
                   help="output folder (ssconv_demo, ssconv_demo_category, ssconv_demo_tracking)")
    p.add_argument("--preset", choices=("cpu", "gpu"), default="cpu",
                   help="instance task only")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a config entry, e.g. train.steps=300 (repeatable)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run_demo_cmd)

    p = sub.add_parser("train", help="train a pose network (BOP dataset, or NOCS for category/tracking)")
    p.add_argument("--task", choices=TASKS, default="instance")
    p.add_argument("--config", help="YAML/JSON run config (InstanceRunConfig, CategoryRunConfig or "
                   "TrackingRunConfig; see README)")
    p.add_argument("--dataset", help="BOP / NOCS dataset root (overrides the config)")
    p.add_argument("--objects", type=_ids, help="comma-separated object ids (category, tracking: "
                   "NOCS class ids)")
    p.add_argument("--out", required=True, help="run folder (resumed if it holds a run)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config entry")
    p.add_argument("--no-resume", action="store_true", help="refuse to continue an existing run")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run_train_cmd)

    p = sub.add_parser("evaluate", help="score a trained run (its task is read from the run folder)")
    p.add_argument("--checkpoint", required=True, help="run folder of `ssconv-jax train`")
    p.add_argument("--dataset", help="BOP / NOCS root (default: the run's dataset)")
    p.add_argument("--split", help="split folder, or NOCS subset such as real/test (default: the "
                   "run's test split)")
    p.add_argument("--iou", choices=("exact", "aabb", "legacy"), default="exact",
                   help="category: 3D IoU of the main table (the legacy value is always printed too)")
    p.add_argument("--objects", type=_ids)
    p.add_argument("--n-iter", type=int, default=None, help="refinement passes (default: config)")
    p.add_argument("--which", choices=("best", "latest"), default="best")
    p.add_argument("--names", choices=("linemod", "synthetic", "ids"), default="linemod",
                   help="object names of the table (linemod)")
    p.add_argument("--out", help="folder for results.json / results_bop.csv (default: run folder)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run_evaluate_cmd)

    p = sub.add_parser("predict", help="pose of one segmented cloud or RGB-D frame + mask")
    p.add_argument("--checkpoint", required=True, help="run folder")
    p.add_argument("--cloud", help=".npy/.npz/.ply/.xyz/.txt cloud (camera frame)")
    p.add_argument("--units", choices=("m", "mm"), default="m", help="units of --cloud (m)")
    p.add_argument("--rgb"), p.add_argument("--depth"), p.add_argument("--mask")
    p.add_argument("--mask-value", type=int, default=None, help="instance id in --mask")
    p.add_argument("--camera", help="camera.json (fx, fy, cx, cy, depth_scale)")
    p.add_argument("--obj-id", type=int, default=None)
    p.add_argument("--n-iter", type=int, default=None)
    p.add_argument("--which", choices=("best", "latest"), default="best")
    p.add_argument("--out", help="pose JSON to write (default: print)")
    p.set_defaults(func=run_predict_cmd)
