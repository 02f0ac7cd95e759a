"""The ``ssconv-jax synth`` subcommand: write a synthetic dataset in the BOP layout (default) or,
with ``--layout nocs``, category-level scenes and videos in the NOCS (REAL275) layout."""

from __future__ import annotations

import argparse
import json

from ssconv_jax.cli.args import add_command, object_ids
from ssconv_jax.cli.errors import UsageError


def add_synth_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``synth`` on an argparse subparsers object."""
    p = add_command(
        subparsers, "synth", func=run_synth,
        help="render a synthetic RGB-D dataset in the BOP (LineMOD) or NOCS (REAL275) layout",
        description="Render procedural objects by ray casting (depth noise, missing pixels, "
                    "occluders, distractors). Default (--layout bop): instance-level frames in "
                    "the BOP layout: camera.json, models/, train/ and test/ scene folders (one "
                    "per object); --models DIR renders your own BOP models instead (DIR holds "
                    "models_info.json and obj_XXXXXX.ply in mm; symmetries from models_info). "
                    "--layout nocs: category-level table scenes (bottle, bowl, "
                    "camera, can, laptop, mug; shapes varied per instance, held-out test "
                    "instances), each a video of a smoothly moving camera, in the NOCS real "
                    "layout: real/{train,test}/scene_<N>/, obj_models/, synth_info.json.",
        examples="  ssconv-jax synth data_synth/lm --n-train 50 --n-test 20 --objects 2,4,8\n"
                 "  ssconv-jax synth data_synth/mine --models my_cad/models --n-train 200\n"
                 "  ssconv-jax synth data/nocs --layout nocs --train-scenes 30 --test-scenes 6 "
                 "--frames 16\n")
    p.add_argument("out_dir", help="dataset root to write")
    p.add_argument("--layout", choices=("bop", "nocs"), default="bop",
                   help="bop (instance level, default) or nocs (category level, videos)")
    bop = p.add_argument_group("bop layout")
    bop.add_argument("--n-train", type=int, default=None, help="train frames per object (50)")
    bop.add_argument("--n-test", type=int, default=None, help="test frames per object (20)")
    bop.add_argument("--objects", type=object_ids, default=None, metavar="IDS",
                     help="comma-separated object ids (default: all 12, or all of --models)")
    bop.add_argument("--models", default=None, metavar="DIR",
                     help="render your own objects: a BOP models/ folder (models_info.json with "
                          "diameters and optional symmetries_discrete / symmetries_continuous, "
                          "obj_XXXXXX.ply in mm), copied into the dataset")
    bop.add_argument("--depth-scale", type=float, default=None, help="mm per depth unit (1.0)")
    nocs = p.add_argument_group("nocs layout")
    nocs.add_argument("--train-scenes", type=int, default=None, help="train videos (10)")
    nocs.add_argument("--test-scenes", type=int, default=None, help="test videos (4)")
    nocs.add_argument("--frames", type=int, default=None, help="frames per video (30)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the scenes (default 0)")
    p.add_argument("--width", type=int, default=640, help="image width in pixels (default 640)")
    p.add_argument("--height", type=int, default=480, help="image height in pixels (default 480)")
    p.add_argument("--backend", choices=("auto", "numpy", "embree"), default="auto",
                   help="ray caster (auto = numpy; embree needs embreex, same results)")
    p.add_argument("--workers", type=int, default=1, help="rendering processes (1)")
    p.add_argument("--clean", action="store_true",
                   help="no clutter/distractors, no depth degradation, fixed lighting")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


_LAYOUT_OPTIONS = {
    "bop": {"n_train": 50, "n_test": 20, "objects": None, "depth_scale": 1.0, "models": None},
    "nocs": {"train_scenes": 10, "test_scenes": 4, "frames": 30},
}


def _layout_options(args) -> dict:
    """The options of ``args.layout`` (defaults filled in); an option of the other layout given
    on the command line is an error rather than silently ignored."""
    for layout, options in _LAYOUT_OPTIONS.items():
        if layout == args.layout:
            continue
        given = [k for k in options if getattr(args, k) is not None]  # argparse default: None
        if given:
            flags = ", ".join("--" + k.replace("_", "-") for k in given)
            raise UsageError(f"{flags} only apply to --layout {layout} "
                             f"(this run writes --layout {args.layout})")
    return {k: d if getattr(args, k) is None else getattr(args, k)
            for k, d in _LAYOUT_OPTIONS[args.layout].items()}


def run_synth(args) -> int:
    opts = _layout_options(args)
    if args.layout == "nocs":
        from ssconv_jax.data.synth.nocs_scenes import NocsSynthConfig, generate_nocs_dataset

        summary = generate_nocs_dataset(
            args.out_dir, opts["train_scenes"], opts["test_scenes"], opts["frames"],
            seed=args.seed, config=NocsSynthConfig.clean() if args.clean else None,
            workers=args.workers, progress=not args.quiet, image_size=(args.width, args.height),
            backend=args.backend)
        print(json.dumps({k: summary[k] for k in ("root", "scenes", "frames", "instances")}))
    else:
        from ssconv_jax.data.synth.bop_scenes import SynthConfig, generate_bop_dataset

        summary = generate_bop_dataset(
            args.out_dir, opts["n_train"], opts["n_test"], objects=opts["objects"],
            seed=args.seed, image_size=(args.width, args.height),
            depth_scale=opts["depth_scale"], config=SynthConfig.clean() if args.clean else None,
            backend=args.backend, workers=args.workers, progress=not args.quiet,
            models_dir=opts["models"])
        print(json.dumps({k: summary[k] for k in ("root", "objects", "frames")}))
    print(f"{sum(summary['frames'].values())} frames in {summary['seconds']:.1f} s "
          f"({summary['frames_per_second']:.1f} frames/s)")
    return 0
