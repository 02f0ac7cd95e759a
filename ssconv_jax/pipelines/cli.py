"""``ssconv-jax demo | train | evaluate | predict`` (instance-level pose).

Thin argparse wrappers over :mod:`ssconv_jax.pipelines.instance_run`; heavy imports happen
inside the command functions so that ``ssconv-jax --help`` stays fast.
"""

from __future__ import annotations

import json
import sys

from ssconv_jax.data.cli import _ids


def _names(kind: str):
    if kind == "linemod":
        from ssconv_jax.data.linemod_meta import LINEMOD_NAMES

        return LINEMOD_NAMES
    if kind == "synthetic":
        from ssconv_jax.data.meshes import object_library

        return {k: v.name for k, v in object_library().items()}
    return {}


def _print_eval(res, title: str) -> None:
    tp = res.throughput
    print(f"\n{title}: {len(res.rows)} samples, mean ADD(-S) accuracy {100 * res.mean_accuracy:.1f} %")
    print(res.table)
    if tp.get("samples_per_s"):
        print(f"inference: {tp['samples_per_s']:.1f} samples/s after the first batch "
              f"(first batch incl. compilation {tp['first_batch_s']:.1f} s)")


def run_demo_cmd(args) -> int:
    from ssconv_jax.pipelines.instance_run import run_demo

    out = run_demo(args.out, args.preset, progress=not args.quiet, overrides=args.set)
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
    from ssconv_jax.pipelines.instance_run import InstanceRunConfig, apply_overrides, train_instance

    cfg = InstanceRunConfig.load(args.config) if args.config else InstanceRunConfig()
    if args.dataset:
        cfg.dataset = args.dataset
    if args.objects:
        cfg.objects = args.objects
    cfg = apply_overrides(cfg, args.set)
    out = train_instance(cfg, args.out, resume=not args.no_resume, progress=not args.quiet)
    s = out["summary"]
    print(f"trained {s['steps']} steps in {s['train_seconds']:.0f} s; best "
          f"{s.get('best_metric')} = {s.get('best_value')} (step {s.get('best_step')})")
    print(f"run folder: {args.out}")
    return 0


def run_evaluate_cmd(args) -> int:
    from ssconv_jax.pipelines.instance_run import evaluate_instance

    res = evaluate_instance(args.checkpoint, args.dataset, args.split, args.objects, args.n_iter,
                            args.out, progress=not args.quiet, which=args.which,
                            names=_names(args.names))
    _print_eval(res, f"{args.dataset or 'run dataset'} / {args.split or 'test split'}")
    return 0


def run_predict_cmd(args) -> int:
    from ssconv_jax.data.inputs import cloud_from_rgbd, load_cloud, write_pose_json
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
    p = sub.add_parser("demo", help="synthetic data -> train -> evaluate (instance-level 6D pose)",
                       description="Generate the embedded synthetic LineMOD-style dataset if "
                       "absent, train the two-stage equivariant InstancePoseNet, evaluate ADD(-S) "
                       "on held-out test frames and print the per-object table. Presets: cpu "
                       "(<= 15 min on 2 cores) and gpu (all objects, longer).")
    p.add_argument("--out", default="ssconv_demo", help="output folder (ssconv_demo)")
    p.add_argument("--preset", choices=("cpu", "gpu"), default="cpu")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a config entry, e.g. train.steps=300 (repeatable)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run_demo_cmd)

    p = sub.add_parser("train", help="train an InstancePoseNet on a BOP dataset")
    p.add_argument("--config", help="YAML/JSON InstanceRunConfig (see README)")
    p.add_argument("--dataset", help="BOP dataset root (overrides the config)")
    p.add_argument("--objects", type=_ids, help="comma-separated object ids")
    p.add_argument("--out", required=True, help="run folder (resumed if it holds a run)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config entry")
    p.add_argument("--no-resume", action="store_true", help="refuse to continue an existing run")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run_train_cmd)

    p = sub.add_parser("evaluate", help="ADD(-S) of a trained run on a BOP dataset")
    p.add_argument("--checkpoint", required=True, help="run folder of `ssconv-jax train`")
    p.add_argument("--dataset", help="BOP root (default: the run's dataset)")
    p.add_argument("--split", help="split folder (default: the run's test split)")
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
