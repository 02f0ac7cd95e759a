"""The ``ssconv-jax convert-nocs`` subcommand: our per-frame ``_gt.json`` from the published
NOCS layout (:mod:`ssconv_jax.data.convert.nocs`)."""

from __future__ import annotations

import argparse

from ssconv_jax.cli.args import add_command, add_quiet


def add_nocs_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``convert-nocs`` on an argparse subparsers object."""
    p = add_command(
        subparsers, "convert-nocs", func=run_convert_nocs,
        help="write training / test ground truth (_gt.json) from the published NOCS data",
        description="Convert the published NOCS layout (REAL275 / CAMERA25; folders real/ or "
                    "Real/, camera/ or CAMERA/, composed depth camera_full_depths/) into our "
                    "per-frame _gt.json. real/train and camera/train: poses fitted from the NOCS "
                    "maps and depth (Umeyama inside RANSAC, as the original's data processing), "
                    "box extents from obj_models/. real/test and camera/val: the published "
                    "gts/{real_test,val}/results_*.pkl, which are Python pickles and are read "
                    "only with --allow-pickle. Writes a report (per instance: inlier ratio and "
                    "RMS residual in mm of the fit) as convert_nocs_report.json and prints one "
                    "summary line per subset.",
        examples="  ssconv-jax convert-nocs data/NOCS --subsets real/train camera/train\n"
                 "  ssconv-jax convert-nocs data/NOCS --out data/nocs_gt --allow-pickle\n")
    p.add_argument("root", help="NOCS root (holds Real/ or real/, CAMERA/ or camera/, "
                                "obj_models/, gts/)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="write a new dataset root here (links to the frames + _gt.json; "
                        "default: _gt.json next to the frames in ROOT)")
    p.add_argument("--subsets", nargs="+", default=None, metavar="SUBSET",
                   help="real/train real/test camera/train camera/val (either spelling; "
                        "default: every subset found)")
    p.add_argument("--allow-pickle", action="store_true",
                   help="read the published test ground-truth pickles (they can run code: only "
                        "for files you trust)")
    p.add_argument("--real-scale", choices=("model", "fit"), default="model",
                   help="REAL scale: the obj_models size file's diagonal (model, as the "
                        "original) or the fitted one (fit)")
    p.add_argument("--overwrite", action="store_true", help="replace existing _gt.json files")
    p.add_argument("--seed", type=int, default=0, help="seed of the RANSAC draws (default 0)")
    add_quiet(p)
    return p


def run_convert_nocs(args) -> int:
    from ssconv_jax.data.convert.nocs import REPORT_FILE, convert_nocs, summary_line

    report = convert_nocs(args.root, args.out, args.subsets, allow_pickle=args.allow_pickle,
                          real_scale=args.real_scale, overwrite=args.overwrite, seed=args.seed,
                          progress=not args.quiet)
    for subset, summary in report["subsets"].items():
        print(summary_line(subset, summary))
    print(f"report: {report['out']}/{REPORT_FILE}")
    return 0
