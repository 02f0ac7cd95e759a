"""Training: config, state, the train step, the loop, checkpoints, run files and logs, data
parallel (jax.sharding, jax.distributed), losses."""
