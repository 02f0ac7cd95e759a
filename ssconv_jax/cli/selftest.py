"""``ssconv-jax selftest``: the command-line face of :func:`ssconv_jax.pipelines.selftest.run_selftest`."""

from __future__ import annotations

import argparse

from ssconv_jax.cli.args import add_command


def add_selftest_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``selftest`` on an argparse subparsers object."""
    p = add_command(
        subparsers, "selftest", func=run_selftest_cmd,
        help="check equivariance and correctness, and time a layer",
        description="1. the steerable basis under random continuous rotations (l <= 3);\n"
                    "2. a 5-block SS-Conv network under the 24 grid rotations (eval and train);\n"
                    "3. one SS-Conv layer against the dense lax convolution (error and time).\n"
                    "Exits 1 if a check fails.",
        examples="  ssconv-jax selftest\n"
                 "  ssconv-jax selftest --grid 64 --mul 8 --json selftest.json\n")
    p.add_argument("--grid", type=int, default=32, help="grid size of the timing test (default 32)")
    p.add_argument("--mul", type=int, default=4,
                   help="multiplicity per l of the timed layer (default 4)")
    p.add_argument("--repeats", type=int, default=5, help="timed repetitions, median taken (default 5)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--json", default=None, help="also write the numbers to this JSON file")
    return p


def run_selftest_cmd(args: argparse.Namespace) -> int:
    from ssconv_jax.common.jsonio import write_json
    from ssconv_jax.pipelines.selftest import run_selftest

    try:
        res = run_selftest(args.grid, args.mul, args.repeats, args.seed)
    except AssertionError as err:  # a failed check, not a crash: say which and exit 1
        print(f"selftest FAILED: {err}")
        return 1
    if args.json:
        write_json(args.json, res)
    return 0
