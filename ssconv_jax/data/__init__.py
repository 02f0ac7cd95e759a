"""Data: readers of the published layouts, synthetic generators in those layouts, shared IO,
samples and batching (numpy only; nothing here imports jax).

* :mod:`ssconv_jax.data.readers`  BOP, DenseFusion LineMOD and NOCS readers
* :mod:`ssconv_jax.data.synth`    meshes, ray caster, renderer, BOP and NOCS scene writers
* :mod:`ssconv_jax.data.io`       ``DatasetFormatError``, checked file readers, user inputs
* :mod:`~ssconv_jax.data.sample`  ``ObjectSample``, back-projection of masked depth
* :mod:`~ssconv_jax.data.batching` fixed-size point sets, fixed-shape batches, epoch shuffles

Import the modules directly; this package imports nothing heavy.
"""
