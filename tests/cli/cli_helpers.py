"""Helpers of the CLI tests: tiny-run overrides and a Ctrl-C at a chosen training step."""

import io
import json
import signal
import sys

import pytest

from ssconv_jax.cli import main
from ssconv_jax.pipelines.scaffold import StepBatches

# the cheapest network to compile (l <= 1, two levels, one stage): the run only has to exist
TINY = "{name: tiny_l1, stages: [[[2, 2]], [[2, 2]]]}"
TINY_SETS = [arg for item in (
    f"model.encoder.backbone={TINY}", "model.steering=null", "model.encoder.n_points=32",
    "model.encoder.grid=16", "model.encoder.voxel_size=0.02", "model.head.kind=mlp", "model.head.hidden=[8]",
    "n_model_points=16",
    "val_fraction=0.0", "train.batch_size=2", "train.log_every=1", "train.checkpoint_every=100000",
) for arg in ("--set", item)]

#: the shared run (tests/cli/conftest.py) trains STEPS steps and is stopped by Ctrl-C at INTERRUPT_STEP
STEPS, INTERRUPT_STEP = 5, 3


def logged_steps(run) -> list[int]:
    """The steps of the training rows of ``run/log.jsonl``."""
    path = run / "log.jsonl"
    if not path.exists():
        return []
    return [json.loads(line)["step"] for line in path.read_text().splitlines() if '"loss"' in line]


def interrupted_main(argv, at_step: int) -> tuple[int, str]:
    """``main(argv)`` with a real SIGINT (what Ctrl-C sends) raised while the loop builds the
    batch of step ``at_step``, i.e. while the device runs the update to step ``at_step`` (the
    time-consuming part of a real step); returns (exit status, stderr)."""
    original = StepBatches.__call__

    def batches(self, step):
        if step == at_step:
            signal.raise_signal(signal.SIGINT)
        return original(self, step)

    err = io.StringIO()
    # a process started in the background by a shell without job control inherits SIGINT
    # ignored (Python then installs no KeyboardInterrupt handler): restore Python's own here
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(StepBatches, "__call__", batches)
            mp.setattr(sys, "stderr", err)
            rc = main(argv)
    finally:
        signal.signal(signal.SIGINT, previous)
    return rc, err.getvalue()
