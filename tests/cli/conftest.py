"""Shared fixtures of the CLI tests: one tiny BOP dataset and one tiny run folder per session."""

import pytest

from ssconv_jax.cli import main
from tests.cli.cli_helpers import INTERRUPT_STEP, STEPS, TINY_SETS, interrupted_main, logged_steps


@pytest.fixture(scope="session")
def cli_dataset(tmp_path_factory):
    """A tiny synthetic BOP dataset (object 2; 4 train, 2 test frames) written by ``ssconv-jax synth``."""
    root = tmp_path_factory.mktemp("cli") / "bop"
    assert main(["synth", str(root), "--n-train", "4", "--n-test", "2", "--objects", "2",
                 "--width", "64", "--height", "48", "--quiet", "--clean", "--backend", "numpy"]) == 0
    return root


@pytest.fixture(scope="session")
def interrupted_run(cli_dataset, tmp_path_factory):
    """``ssconv-jax train`` of a tiny network (STEPS steps) stopped by Ctrl-C at INTERRUPT_STEP:
    {"run", "argv", "rc", "err", "logged", "saved"} (``logged``: the logged steps when it stopped,
    ``saved``: the names in checkpoints/ then; a test may resume the run)."""
    run = tmp_path_factory.mktemp("cli") / "run"
    argv = ["train", "--dataset", str(cli_dataset), "--out", str(run), "--quiet",
            "--set", f"train.steps={STEPS}"] + TINY_SETS
    rc, err = interrupted_main(argv, INTERRUPT_STEP)
    saved = sorted(p.name for p in (run / "checkpoints").iterdir()) if (run / "checkpoints").is_dir() else []
    return {"run": run, "argv": argv, "rc": rc, "err": err, "logged": logged_steps(run), "saved": saved}
