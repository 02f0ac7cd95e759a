"""``ssconv-jax export RUN OUT``: a run's parameters-only file (params + batch_stats + the
config that rebuilds the network; :mod:`ssconv_jax.training.export`), which ``predict
--checkpoint`` accepts in place of the run folder."""

from __future__ import annotations

import argparse
from pathlib import Path

from ssconv_jax.cli.args import add_command
from ssconv_jax.cli.errors import UsageError

__all__ = ["add_export_parser", "run_export_cmd"]

#: the run folder inside a ``ssconv-jax demo`` output folder
DEMO_RUN = "run"


def run_export_cmd(args: argparse.Namespace) -> int:
    from ssconv_jax.pipelines.run_config import export_run
    from ssconv_jax.training.run_files import CONFIG_FILE

    run = Path(args.run)
    if not (run / CONFIG_FILE).exists() and (run / DEMO_RUN / CONFIG_FILE).exists():
        run = run / DEMO_RUN  # a demo folder: its run
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise UsageError(f"{out} exists; pass --overwrite to replace it")
    info = export_run(run, out, which=args.which)
    print(f"exported the {info['task']} run {run} (step {info['step']}, {args.which} checkpoint) "
          f"to {out}: {info['bytes'] / 1e6:.2f} MB")
    return 0


def add_export_parser(sub) -> argparse.ArgumentParser:
    """Register ``export`` on an argparse subparsers object."""
    p = add_command(
        sub, "export", func=run_export_cmd,
        help="write a run's parameters-only file (for predict, to ship or commit)",
        description="Write the network of a run folder as one file: params, batch_stats and the\n"
                    "run's config.json (what rebuilds the network), no optimiser state or\n"
                    "checkpoint history; msgpack (flax.serialization), no pickle. `ssconv-jax\n"
                    "predict --checkpoint FILE` takes it in place of the run folder. RUN may be\n"
                    "a demo folder (its run/ is exported).",
        examples="  ssconv-jax export runs/lm lm.msgpack\n"
                 "  ssconv-jax export ssconv_demo_instance demo_instance.msgpack --which latest\n")
    p.add_argument("run", help="run folder of `ssconv-jax train` (or a `ssconv-jax demo` folder)")
    p.add_argument("out", help="file to write (e.g. run.msgpack)")
    p.add_argument("--which", choices=("best", "latest"), default="best",
                   help="checkpoint to export (default best; the latest where a run has none)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    return p
