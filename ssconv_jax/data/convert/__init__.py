"""Converters of published dataset layouts into the files our readers train on
(:mod:`~ssconv_jax.data.convert.nocs`: NOCS REAL275 / CAMERA25 -> per-frame ``_gt.json``)."""
