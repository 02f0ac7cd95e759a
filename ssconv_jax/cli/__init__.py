"""The ``ssconv-jax`` command.

Each subcommand lives next to the library code it drives and registers itself through an
``add_*_parser(subparsers)`` function; this file only wires them together, so that importing the
CLI stays cheap (heavy imports happen inside the subcommand functions).
"""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ssconv-jax",
        description="Sparse Steerable Convolutions in JAX: self-checks, data, training.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    from ssconv_jax.pipelines.selftest import add_selftest_parser

    add_selftest_parser(sub)
    try:
        from ssconv_jax.cli.synth import add_synth_parser
    except ImportError:  # data subpackage not installed in this build
        pass
    else:
        add_synth_parser(sub)
    from ssconv_jax.cli.tasks import add_instance_parsers

    add_instance_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
