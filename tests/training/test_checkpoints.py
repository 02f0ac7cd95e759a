"""save / restore / latest_step of whole train states (ssconv_jax/training/checkpoints.py)."""

import jax
import pytest

from ssconv_jax.training.checkpoints import abstract_tree, latest_step, restore_checkpoint, save_checkpoint
from ssconv_jax.training.config import TrainConfig
from ssconv_jax.training.state import TrainState, init_train_state
from tests.training.tiny_regression import TASK, assert_trees_equal, batch_fn


def test_save_and_restore_checkpoint_helpers(tmp_path):
    cfg = TrainConfig(steps=1, out_dir=None, progress=False)
    state = init_train_state(TASK, cfg, batch_fn(0))
    path = save_checkpoint(tmp_path / "ck", state, metrics={"mse": 1.0})
    assert path.name == "0" and latest_step(tmp_path / "ck") == 0
    back = restore_checkpoint(path, state)
    assert isinstance(back, TrainState)
    assert_trees_equal(back, state, atol=0)
    with pytest.raises(FileNotFoundError):
        restore_checkpoint(tmp_path / "empty")
    assert latest_step(tmp_path / "missing") is None

    # a later step; the folder, its parent run folder and the step folder all resolve
    later = state.replace(step=state.step + 5)
    save_checkpoint(tmp_path / "run" / "checkpoints", state)
    save_checkpoint(tmp_path / "run" / "checkpoints", later)
    assert latest_step(tmp_path / "run") == latest_step(tmp_path / "run" / "checkpoints") == 5
    assert int(restore_checkpoint(tmp_path / "run")["step"]) == 5
    assert int(restore_checkpoint(tmp_path / "run" / "checkpoints" / "0")["step"]) == 0
    assert int(restore_checkpoint(tmp_path / "run", step=0)["step"]) == 0
    raw = restore_checkpoint(tmp_path / "run")  # no target: plain dicts, enough for inference
    assert_trees_equal(raw["params"], later.params, atol=0)


def test_abstract_tree_keeps_shapes_and_dtypes():
    tree = {"a": jax.numpy.zeros((2, 3)), "b": jax.ShapeDtypeStruct((4,), jax.numpy.int32)}
    skeleton = abstract_tree(tree)
    assert skeleton["a"].shape == (2, 3) and skeleton["a"].dtype == jax.numpy.float32
    assert skeleton["b"].shape == (4,) and skeleton["b"].dtype == jax.numpy.int32
    assert skeleton["a"].sharding.device_set == {jax.devices()[0]}
