"""``ssconv_jax.cli.errors``: which exceptions are user errors, and their one-line messages."""

import argparse
from pathlib import Path

import pytest
import yaml

from ssconv_jax.cli.errors import EXIT_INTERRUPTED, EXIT_USAGE, UsageError, exit_code, one_line
from ssconv_jax.common.config import ConfigError
from ssconv_jax.core.checks import CapacityOverflowError
from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.training.loop import TrainingInterrupted

# its module-scoped (or cached) runs and networks are built once: keep its tests on one worker
pytestmark = pytest.mark.xdist_group("cli_runs")


def test_user_errors_exit_2():
    for exc in (ValueError("x"), FileNotFoundError(2, "No such file or directory", "a.yaml"),
                NotADirectoryError("x"), ConfigError("TrainConfig.steps: expected an int"),
                DatasetFormatError("ds/scene_gt.json", "bad"), CapacityOverflowError("rows"),
                UsageError("--flag"), yaml.YAMLError("bad")):
        assert exit_code(exc) == EXIT_USAGE, exc


def test_interrupts_exit_130_and_bugs_are_not_caught():
    assert exit_code(KeyboardInterrupt()) == EXIT_INTERRUPTED
    ti = TrainingInterrupted("checkpoint at step 3 saved; rerun the same command to resume", 3,
                             Path("run/checkpoints"))
    assert exit_code(ti) == EXIT_INTERRUPTED
    for bug in (RuntimeError("x"), TypeError("x"), KeyError("x"), AssertionError(),
                argparse.ArgumentTypeError("x")):
        assert exit_code(bug) is None, bug


def test_one_line():
    assert one_line(FileNotFoundError(2, "No such file or directory", "a.yaml")) == \
        "a.yaml: No such file or directory"
    assert one_line(ValueError("first\n  second\n\n")) == "first second"
    assert one_line(DatasetFormatError("d/x.json", "missing key")) == "d/x.json: missing key"
    assert one_line(ValueError()) == "ValueError"
