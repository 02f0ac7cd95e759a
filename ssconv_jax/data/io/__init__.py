"""Shared IO of the data layer: the error type that names a file, checked file readers and the
user-input loaders (clouds, RGB-D frames, camera files, pose JSON) of ``ssconv-jax predict``."""
