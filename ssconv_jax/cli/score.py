"""The ``ssconv-jax score`` subcommand: re-score a folder of NOCS-format result files (ours or,
opt-in, the published pickles of other methods) with the exact and the legacy 3D IoU side by
side, or tracked sequences under the exact and the 6-PACK protocol."""

from __future__ import annotations

import argparse

from ssconv_jax.cli.args import add_command

PROTOCOL_CHOICES = ("both", "exact", "6pack")


def add_score_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``score`` on an argparse subparsers object."""
    p = add_command(
        subparsers, "score", func=run_score,
        help="re-score NOCS-format result files (exact and legacy IoU; tracking protocols)",
        description="Score every result file of DIR. Per-image NOCS result dicts (our .npz, "
                    "or the results_*.pkl of NOCS, SPD, DualPoseNet, ... with --allow-pickle): "
                    "the mAP table with the exact oriented-box 3D IoU and with the legacy NOCS "
                    "IoU (its axis bug, as in the published tables) side by side, and the "
                    "per-class tables. Tracked sequences (.npz: class_id, pred_RTs, pred_scales, "
                    "gt_RTs, gt_scales, optional init_*): the tracking table under --protocol "
                    "exact (ours), 6pack (6-PACK's benchmark.py rules) or both.",
        examples="  ssconv-jax score runs/cat/eval/nocs-real_test/predictions\n"
                 "  ssconv-jax score results/nocs_results/real_test --allow-pickle --out s.json\n"
                 "  ssconv-jax score runs/track/sequences --protocol 6pack\n")
    p.add_argument("dir", help="folder of result files (*.npz; *.pkl with --allow-pickle)")
    p.add_argument("--allow-pickle", action="store_true",
                   help="read *.pkl result files (pickles can run code: only files you trust)")
    p.add_argument("--protocol", choices=PROTOCOL_CHOICES, default="both",
                   help="tracking results: exact, 6pack or both side by side (default both)")
    p.add_argument("--out", default=None, metavar="FILE.json", help="also write the scores here")
    return p


def run_score(args) -> int:
    from ssconv_jax.common.jsonio import write_json
    from ssconv_jax.data.readers.nocs_results import read_result_folder

    kind, results = read_result_folder(args.dir, allow_pickle=args.allow_pickle)
    if kind == "image":
        from ssconv_jax.metrics.nocs_map import compare_table, evaluate_nocs, image_arrays

        for r in results:  # a bad file is named before anything is scored
            image_arrays(r, r["file"])
        evals = {"exact IoU": evaluate_nocs(results, "exact"),
                 "legacy IoU": evaluate_nocs(results, "legacy")}
        print(f"{len(results)} images, {int(evals['exact IoU'].n_gt.sum())} ground-truth and "
              f"{int(evals['exact IoU'].n_pred.sum())} predicted instances")
        print(compare_table(evals))
        for name, ev in evals.items():
            print(f"\nper class, {name}:\n{ev.table()}")
        doc = {"kind": kind, "n_files": len(results), "exact": evals["exact IoU"].to_dict(),
               "legacy": evals["legacy IoU"].to_dict()}
    else:
        from ssconv_jax.metrics.tracking import protocols_table, tracking_metrics

        names = ("exact", "6pack") if args.protocol == "both" else (args.protocol,)
        evals = {n: tracking_metrics(results, protocol=n) for n in names}
        print(f"{len(results)} tracked sequences")
        print(protocols_table(evals))
        doc = {"kind": kind, "n_files": len(results), **{n: e.to_dict() for n, e in evals.items()}}
    if args.out:
        write_json(args.out, doc)
        print(f"scores: {args.out}")
    return 0
