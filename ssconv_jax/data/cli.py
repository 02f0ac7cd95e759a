"""The ``ssconv-jax synth`` subcommand: write a synthetic dataset in the BOP layout."""

from __future__ import annotations

import argparse
import json


def _ids(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated object ids, got {text!r}")\
            from None


def add_synth_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``synth`` on an argparse subparsers object."""
    p = subparsers.add_parser(
        "synth",
        help="render a synthetic RGB-D dataset in the BOP (LineMOD) layout",
        description="Render procedural objects by ray casting (depth noise, missing pixels, "
                    "occluders, distractors) and write them in the BOP layout: camera.json, "
                    "models/, train/ and test/ scene folders (one per object).",
    )
    p.add_argument("out_dir", help="dataset root to write")
    p.add_argument("--n-train", type=int, default=50, help="train frames per object (50)")
    p.add_argument("--n-test", type=int, default=20, help="test frames per object (20)")
    p.add_argument("--objects", type=_ids, default=None,
                   help="comma-separated object ids (default: all 12)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--depth-scale", type=float, default=1.0, help="mm per depth unit (1.0)")
    p.add_argument("--backend", choices=("auto", "numpy", "embree"), default="auto",
                   help="ray caster (auto = numpy; embree needs embreex, same results)")
    p.add_argument("--workers", type=int, default=1, help="rendering processes (1)")
    p.add_argument("--clean", action="store_true",
                   help="no clutter, no depth degradation, fixed lighting")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_synth)
    return p


def run_synth(args) -> int:
    from ssconv_jax.data.synth import SynthConfig, generate_bop_dataset

    summary = generate_bop_dataset(
        args.out_dir, args.n_train, args.n_test, objects=args.objects, seed=args.seed,
        image_size=(args.width, args.height), depth_scale=args.depth_scale,
        config=SynthConfig.clean() if args.clean else None, backend=args.backend,
        workers=args.workers, progress=not args.quiet)
    print(json.dumps({k: summary[k] for k in ("root", "objects", "frames")}))
    print(f"{sum(summary['frames'].values())} frames in {summary['seconds']:.1f} s "
          f"({summary['frames_per_second']:.1f} frames/s)")
    return 0
