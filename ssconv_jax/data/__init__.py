"""Synthetic RGB-D objects in the real on-disk formats, dataset readers and batching.

Modules (import them directly; this package imports nothing heavy):

* :mod:`~ssconv_jax.data.meshes`   procedural object library (metres, vertex colours, BOP models)
* :mod:`~ssconv_jax.data.raycast`  first-hit ray casting (numpy; Embree when embreex is installed)
* :mod:`~ssconv_jax.data.render`   RGB-D rendering, depth sensor model, shading
* :mod:`~ssconv_jax.data.poses`    view-sphere poses
* :mod:`~ssconv_jax.data.synth`    synthetic frames and ``generate_bop_dataset`` (BOP layout)
* :mod:`~ssconv_jax.data.category_meshes` NOCS category shape families (``category_model``)
* :mod:`~ssconv_jax.data.nocs_synth` category scenes/videos, ``generate_nocs_dataset`` (NOCS layout)
* :mod:`~ssconv_jax.data.bop`      BOP reader (lm, lmo, synthetic)
* :mod:`~ssconv_jax.data.linemod`  DenseFusion ``Linemod_preprocessed`` reader
* :mod:`~ssconv_jax.data.nocs`     NOCS (REAL275 / CAMERA) reader: ``NocsDataset``, ``read_frame``,
  ``instance_points``, ``load_published_gts`` (pickles, opt-in), ``umeyama_similarity``
* :mod:`~ssconv_jax.data.sample`   ``ObjectSample``, back-projection, checked file loading
* :mod:`~ssconv_jax.data.batching` fixed-size point sets and fixed-shape batches
* :mod:`~ssconv_jax.data.errors`   ``DatasetFormatError`` (a ``ValueError`` naming the file)
* :mod:`~ssconv_jax.data.cli`      the ``ssconv-jax synth`` subcommand (``--layout bop|nocs``)
"""
