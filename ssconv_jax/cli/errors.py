"""How the ``ssconv-jax`` command reports failures.

A *user error* (a bad argument, a missing file, an invalid config key or value, a dataset that
does not follow its format, a capacity too small for the data) is printed as one line,
``ssconv-jax <command>: error: <message>``, and exits with :data:`EXIT_USAGE` (2, as argparse
does); ``--debug`` prints the full traceback instead. Ctrl-C exits with :data:`EXIT_INTERRUPTED`
(130 = 128 + SIGINT, the shell convention). Anything else is a bug: its traceback is printed and
the exit status is 1.

The exception classes of the heavy layers are looked up in ``sys.modules`` instead of being
imported: an exception of a class whose module was never imported cannot have been raised, and
not importing them keeps ``ssconv-jax --help`` free of jax.
"""

from __future__ import annotations

import contextlib
import sys
import warnings
from collections.abc import Iterator

__all__ = ["EXIT_INTERRUPTED", "EXIT_USAGE", "UsageError", "exit_code", "one_line", "one_line_warnings"]

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130

#: (module, class name) of the user-error classes that are not builtins.
_USER_ERRORS = (
    ("ssconv_jax.common.config", "ConfigError"),
    ("ssconv_jax.data.io.errors", "DatasetFormatError"),
    ("ssconv_jax.core.checks", "CapacityOverflowError"),
    ("ssconv_jax.common.filelock", "FolderLockedError"),  # another process trains into --out
    ("yaml", "YAMLError"),  # a config file loaded without the ConfigError wrapper
)
#: Raised by the training loop after saving a checkpoint on Ctrl-C; has ``step`` and
#: ``checkpoint_dir`` and a message that tells how to resume.
_INTERRUPTED = ("ssconv_jax.training.loop", "TrainingInterrupted")
# Builtins that are the user's doing: a wrong value, or a path that is missing / of the wrong kind
# / already there (results that would be overwritten, a run folder that is not to be resumed).
_BUILTIN_USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError,
                        IsADirectoryError, PermissionError)


class UsageError(Exception):
    """A command-line mistake found after parsing (e.g. flags that do not go together); the
    message names the flag."""


def _loaded(module: str, name: str) -> type | None:
    mod = sys.modules.get(module)
    cls = getattr(mod, name, None) if mod is not None else None
    return cls if isinstance(cls, type) else None


def exit_code(exc: BaseException) -> int | None:
    """:data:`EXIT_INTERRUPTED` for Ctrl-C (with or without a saved checkpoint),
    :data:`EXIT_USAGE` for a user error, None for a bug."""
    interrupted = _loaded(*_INTERRUPTED)
    if isinstance(exc, KeyboardInterrupt) or (interrupted is not None and isinstance(exc, interrupted)):
        return EXIT_INTERRUPTED
    user = _BUILTIN_USER_ERRORS + (UsageError,) + tuple(
        c for c in (_loaded(m, n) for m, n in _USER_ERRORS) if c is not None)
    return EXIT_USAGE if isinstance(exc, user) else None


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line (an OSError as ``<file>: <reason>``)."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}"
    else:
        text = str(exc)
    text = " ".join(part.strip() for part in text.splitlines() if part.strip())
    return text or type(exc).__name__


@contextlib.contextmanager
def one_line_warnings(prog: str) -> Iterator[None]:
    """Within the block, a warning is printed to stderr as one line, ``<prog>: warning:
    <message>`` (Python's default adds the file, the line and the source line of the warn call,
    which mean nothing to a user of the command). The warning filters are left as they are."""
    def show(message, category, filename, lineno, file=None, line=None):
        print(f"{prog}: warning: {' '.join(str(message).split())}", file=file or sys.stderr)

    with warnings.catch_warnings():
        warnings.showwarning = show
        yield
