"""The ``ssconv-jax`` command.

Each subcommand module (``selftest``, ``synth``, ``config``, ``tasks``, ``predict``,
``export``) registers its parsers through an ``add_*_parser(subparsers)`` function; this file
wires them together and turns failures into exit statuses (:mod:`ssconv_jax.cli.errors`): a
user error prints one line and exits 2 (``--debug``: the traceback instead), Ctrl-C exits 130,
a bug prints its traceback.

Importing the CLI and ``ssconv-jax --help`` stay cheap: the command functions import the heavy
modules (jax, the pipelines) when they run. This package is the only place where imports sit
inside functions.
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback

from ssconv_jax import __version__
from ssconv_jax.cli.config import add_config_parser
from ssconv_jax.cli.errors import EXIT_INTERRUPTED, UsageError, exit_code, one_line, one_line_warnings
from ssconv_jax.cli.export import add_export_parser
from ssconv_jax.cli.nocs import add_nocs_parser
from ssconv_jax.cli.predict import add_predict_parser
from ssconv_jax.cli.score import add_score_parser
from ssconv_jax.cli.selftest import add_selftest_parser
from ssconv_jax.cli.synth import add_synth_parser
from ssconv_jax.cli.tasks import add_task_parsers
from ssconv_jax.common.host_memory import restart_with_hugepages
from ssconv_jax.common.versions import package_version

__all__ = ["NO_CACHE_ENV", "ParseError", "build_parser", "compilation_cache_dir", "console_main",
           "main", "use_compilation_cache", "version_text"]

PROG = "ssconv-jax"


class ParseError(UsageError):
    """An argparse error; ``prog`` is the (sub)command whose arguments were wrong."""

    def __init__(self, prog: str, message: str):
        super().__init__(message)
        self.prog = prog


class _Parser(argparse.ArgumentParser):
    """Raises :class:`ParseError` instead of printing the usage and exiting, so that every error
    ends in the same one line (subparsers inherit the class)."""

    def error(self, message: str):
        raise ParseError(self.prog, f"{message} (see `{self.prog} --help`)")


def version_text() -> str:
    """``ssconv-jax <version> (jax ..., jaxlib ..., flax ...)``, read from the installed package
    metadata (jax itself is not imported)."""
    deps = ", ".join(f"{n} {package_version(n)}" for n in ("jax", "jaxlib", "flax"))
    return f"{PROG} {__version__} ({deps})"


class _VersionAction(argparse.Action):
    """``--version``: like argparse's, but the text is built only when asked for."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(version_text())
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Sparse Steerable Convolutions in JAX: self-checks, synthetic data, and\n"
                    "training / evaluating / applying the pose networks (instance, category,\n"
                    "tracking). `ssconv-jax COMMAND --help` describes each command.",
        epilog="examples:\n  ssconv-jax selftest\n  ssconv-jax demo --task category\n"
               "  ssconv-jax train --help",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action=_VersionAction,
                        help="print the versions of ssconv-jax, jax and flax and exit")
    parser.add_argument("--debug", action="store_true",
                        help="on an error, print the full traceback instead of one line")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                title="commands", help="one of:")
    add_selftest_parser(sub)
    add_synth_parser(sub)
    add_task_parsers(sub)
    add_predict_parser(sub)
    add_export_parser(sub)
    add_config_parser(sub)
    add_nocs_parser(sub)
    add_score_parser(sub)
    for p in sub.choices.values():  # `ssconv-jax train ... --debug` works too
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="on an error, print the full traceback instead of one line")
    return parser


#: ``SSCONV_JAX_NO_CACHE=1`` turns the command's persistent compilation cache off
NO_CACHE_ENV = "SSCONV_JAX_NO_CACHE"


def compilation_cache_dir() -> str:
    """Where the command keeps compiled XLA programs between runs (JAX's persistent
    compilation cache): ``$XDG_CACHE_HOME/ssconv-jax/xla`` (default ``~/.cache/ssconv-jax/xla``)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "ssconv-jax", "xla")


def use_compilation_cache() -> None:
    """Point JAX's persistent compilation cache at :func:`compilation_cache_dir`, so that a
    second ``demo`` / ``train`` / ``evaluate`` of the same network skips its compilation (a
    minute or more on a CPU). Left alone when ``JAX_COMPILATION_CACHE_DIR`` is set already,
    when ``SSCONV_JAX_NO_CACHE`` is set, or when jax is imported already (in-process use: the
    setting is read when jax is imported)."""
    if os.environ.get(NO_CACHE_ENV) or "JAX_COMPILATION_CACHE_DIR" in os.environ or "jax" in sys.modules:
        return
    os.environ["JAX_COMPILATION_CACHE_DIR"] = compilation_cache_dir()


def main(argv: list[str] | None = None) -> int:
    """Run ``ssconv-jax`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status.

    0: done; 1: a check failed (selftest) or a bug (its exception propagates); 2: a user error
    (one line on stderr: ``ssconv-jax <command>: error: <message>``); 130: interrupted (Ctrl-C).
    Warnings are one line each too: ``ssconv-jax <command>: warning: <message>``.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    use_compilation_cache()  # before parsing: checking --task imports the pipelines (and jax)
    debug = "--debug" in argv  # until parsing has succeeded
    prog = PROG
    try:
        args, extra = build_parser().parse_known_args(argv)
        prog, debug = f"{PROG} {args.command}", args.debug
        if extra:  # argparse would blame the top-level parser for a subcommand's extra arguments
            raise ParseError(prog, f"unrecognized arguments: {' '.join(extra)} (see `{prog} --help`)")
        with one_line_warnings(prog):
            return int(args.func(args) or 0)
    except (Exception, KeyboardInterrupt) as exc:
        code = exit_code(exc)
        if code is None:  # a bug: Python prints the traceback, exit status 1
            raise
        if debug:
            traceback.print_exc()
        else:
            print(_message(exc, exc.prog if isinstance(exc, ParseError) else prog, code),
                  file=sys.stderr)
        return code


def _message(exc: BaseException, prog: str, code: int) -> str:
    if code == EXIT_INTERRUPTED:  # TrainingInterrupted says where the checkpoint is
        text = one_line(exc) if str(exc) else ""
        return f"{prog}: {text}" if text.startswith("interrupted") else \
            f"{prog}: interrupted" + (f": {text}" if text else "")
    return f"{prog}: error: {one_line(exc)}"


def console_main() -> None:
    """The installed ``ssconv-jax`` script: :func:`main` on ``sys.argv``, in a process started
    with transparent huge pages for XLA's large buffers
    (``common.host_memory.restart_with_hugepages``: re-executes once, before jax is imported;
    ``SSCONV_JAX_SYSTEM_MALLOC=1`` keeps glibc's defaults)."""
    restart_with_hugepages()
    sys.exit(main())


if __name__ == "__main__":
    console_main()
