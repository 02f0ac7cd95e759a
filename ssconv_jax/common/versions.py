"""The versions a run was made with (stamped into every run folder's config.json)."""

from __future__ import annotations

import importlib.metadata

__all__ = ["PACKAGES", "package_version", "package_versions"]

#: What decides whether a run folder's parameters and config still load and mean the same.
PACKAGES = ("ssconv_jax", "jax", "jaxlib", "flax", "e3nn_jax", "orbax-checkpoint")


def package_version(name: str) -> str:
    """The installed version of ``name`` (package metadata; nothing is imported), or
    "not installed"."""
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def package_versions() -> dict[str, str]:
    """{package: version} of :data:`PACKAGES`."""
    return {name: package_version(name) for name in PACKAGES}
