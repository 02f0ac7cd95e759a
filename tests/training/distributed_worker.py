"""One process of the 2-process ``jax.distributed`` run of tests/training/test_distributed.py
(not a test file): ``python -m tests.training.distributed_worker PROCESS_ID NUM_PROCESSES PORT OUT``.

Each process joins the run through a localhost coordinator on PORT (process 0 hosts it), trains
a tiny Dense-BatchNorm-Dropout regression net on the mesh of all processes' CPU devices with the
global batch (every process computes the same ``batch_fn(step)``; the Trainer transfers only its
own rows) and writes its final parameters, batch statistics and losses to OUT as JSON.
NUM_PROCESSES 1 is the single-process reference run of the same global batch (with
``XLA_FLAGS=--xla_force_host_platform_device_count=2``: the same 2-device partitioning).

The net is tiny_regression's without the bias of the layer before the batch norm: that bias gets
only a float-noise gradient (the norm removes it), which Adam scales up to full-size steps, so it
would differ between device counts by summation order alone and hide the comparison.
"""

from __future__ import annotations

import json
import sys

STEPS = 6


def _task():
    import flax.linen as nn
    import jax.numpy as jnp

    from ssconv_jax.training.state import TrainTask

    class Net(nn.Module):
        @nn.compact
        def __call__(self, x, train: bool):
            x = nn.Dense(16, use_bias=False)(x)
            x = nn.BatchNorm(use_running_average=not train, momentum=0.9)(x)
            x = nn.Dropout(0.1, deterministic=not train)(nn.relu(x))
            return nn.Dense(1)(x)

    net = Net()

    def loss(params, batch_stats, batch, rng, train):
        pred, upd = net.apply({"params": params, "batch_stats": batch_stats}, batch["x"],
                              train=True, rngs={"dropout": rng}, mutable=["batch_stats"])
        return jnp.mean((pred - batch["y"]) ** 2), (upd["batch_stats"], {})

    return TrainTask(init=lambda rng, b: net.init(rng, b["x"], train=False), loss=loss)


def main(argv: list[str]) -> None:
    process_id, num_processes, port, out = int(argv[0]), int(argv[1]), int(argv[2]), argv[3]
    import jax

    from ssconv_jax.training.parallel import initialize_distributed

    if num_processes > 1:  # before any other jax call; CPU collectives over gloo (parallel.py)
        initialize_distributed(f"localhost:{port}", num_processes, process_id,
                               initialization_timeout=60)
    import numpy as np

    from ssconv_jax.training.loop import train
    from tests.training.tiny_regression import batch_fn, config

    losses: list[float] = []
    state, summary = train(_task(), config(None, steps=STEPS, log_every=1, eval_every=0), batch_fn,
                           callback=lambda step, m: losses.append(float(m["loss"])))
    result = {
        "process_index": jax.process_index(), "process_count": jax.process_count(),
        "devices": jax.device_count(), "local_devices": jax.local_device_count(),
        "steps": summary["steps"], "losses": losses,
        "params": [np.asarray(x).tolist() for x in jax.tree.leaves(state.params)],
        "batch_stats": [np.asarray(x).tolist() for x in jax.tree.leaves(state.batch_stats)],
    }
    with open(out, "w") as fh:
        json.dump(result, fh)


if __name__ == "__main__":
    main(sys.argv[1:])
