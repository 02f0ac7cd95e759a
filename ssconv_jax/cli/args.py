"""Argument types and flags shared by the subcommands of ``ssconv-jax``."""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Callable, Iterator

__all__ = ["TASK_CHOICES", "LazyChoices", "add_command", "add_quiet", "add_set", "add_task", "object_ids",
           "positive_int", "task_names"]


def object_ids(text: str) -> list[int]:
    """``"1,5,9"`` -> ``[1, 5, 9]`` (an argparse ``type``; blanks between commas are ignored).

    Raises:
      argparse.ArgumentTypeError naming the text when an entry is not an integer.
    """
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integer ids such as 1,5,9, got {text!r}") from None


def positive_int(text: str) -> int:
    """``"2"`` -> 2 (an argparse ``type``): ArgumentTypeError naming the text unless an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def task_names() -> list[str]:
    """The task names of :mod:`ssconv_jax.pipelines.registry` (imports the pipelines, so jax)."""
    return list(importlib.import_module("ssconv_jax.pipelines.registry").TASKS)


class LazyChoices:
    """argparse ``choices`` looked up when used: ``--task`` takes the registry's task names, but
    importing the registry imports jax, which ``ssconv-jax --help`` must not pay for. argparse
    only looks at the choices when it checks a given value or prints that subcommand's help
    (give the action a ``metavar`` so that building the parser does not)."""

    def __init__(self, names: Callable[[], list[str]]):
        self._names = names

    def __contains__(self, value) -> bool:
        return value in self._names()

    def __iter__(self) -> Iterator[str]:
        return iter(self._names())

    def __len__(self) -> int:
        return len(self._names())

    def __repr__(self) -> str:
        return repr(self._names())


#: ``--task`` choices: the registry's tasks, looked up when first needed.
TASK_CHOICES = LazyChoices(task_names)


def add_task(parser: argparse.ArgumentParser, default: str | None = "instance") -> None:
    """``--task NAME``, checked against the registry when given."""
    parser.add_argument("--task", choices=TASK_CHOICES, default=default, metavar="TASK",
                        help="task of the registry: %(choices)s" +
                             (" (default %(default)s)" if default else ""))


def add_set(parser: argparse.ArgumentParser) -> None:
    """``--set KEY=VALUE`` (repeatable) run-config overrides."""
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", default=None,
                        help="override a run-config entry, value parsed as YAML, e.g. "
                             "--set train.steps=300 --set model.head.kind=mlp (repeatable; "
                             "`ssconv-jax config` prints every key)")


def add_quiet(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def add_command(subparsers, name: str, *, help: str, description: str, examples: str,
                func: Callable) -> argparse.ArgumentParser:
    """A subcommand whose help keeps the line breaks of ``description`` and ends with
    ``examples`` (an "examples:" epilog: each command is an ``ssconv-jax ...`` line); ``func(args)``
    runs it and returns the exit status."""
    p = subparsers.add_parser(name, help=help, description=description,
                              epilog="examples:\n" + examples.rstrip(),
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.set_defaults(func=func)
    return p
