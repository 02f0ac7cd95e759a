"""Training: config, state and a free pure train step, the loop, checkpoints, run files and logs,
data parallel (jax.sharding, jax.distributed), losses.

The curated public API; each name's home module is listed beside it::

    config        TrainConfig, make_schedule, make_optimizer
    state         TrainTask, TrainState, init_train_state, train_step
    loop          Trainer, train, NonFiniteLossError, TrainingInterrupted
    checkpoints   save_checkpoint, restore_checkpoint, latest_step, CHECKPOINT_DIR, BEST_DIR
    run_files     save_run_config, load_run_config, read_log, plot_log, CONFIG_FILE, LOG_FILE, PLOT_FILE
    recorder      RunRecorder (the run folder of one train call)
    parallel      make_mesh, shard_batch, replicate, initialize_distributed, ...
    losses        point_matching_loss
"""

from ssconv_jax.training.checkpoints import (
    BEST_DIR,
    CHECKPOINT_DIR,
    latest_step,
    restore_checkpoint,
    save_checkpoint,
)
from ssconv_jax.training.config import TrainConfig, make_optimizer, make_schedule
from ssconv_jax.training.loop import NonFiniteLossError, Trainer, TrainingInterrupted, train
from ssconv_jax.training.losses import point_matching_loss
from ssconv_jax.training.parallel import (
    DATA_AXIS,
    batch_sharding,
    initialize_distributed,
    make_mesh,
    mesh_size,
    place,
    replicate,
    replicated_sharding,
    shard_batch,
)
from ssconv_jax.training.recorder import RunRecorder
from ssconv_jax.training.run_files import (
    CONFIG_FILE,
    LOG_FILE,
    PLOT_FILE,
    load_run_config,
    plot_log,
    read_log,
    save_run_config,
)
from ssconv_jax.training.state import TrainState, TrainTask, init_train_state, train_step

__all__ = [
    "BEST_DIR",
    "CHECKPOINT_DIR",
    "CONFIG_FILE",
    "DATA_AXIS",
    "LOG_FILE",
    "PLOT_FILE",
    "NonFiniteLossError",
    "RunRecorder",
    "TrainConfig",
    "TrainState",
    "TrainTask",
    "Trainer",
    "TrainingInterrupted",
    "batch_sharding",
    "init_train_state",
    "initialize_distributed",
    "latest_step",
    "load_run_config",
    "make_mesh",
    "make_optimizer",
    "make_schedule",
    "mesh_size",
    "place",
    "plot_log",
    "point_matching_loss",
    "read_log",
    "replicate",
    "replicated_sharding",
    "restore_checkpoint",
    "save_checkpoint",
    "save_run_config",
    "shard_batch",
    "train",
    "train_step",
]
