"""Average pooling of a SparseTensor over a pooling rulebook (pure functions)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ssconv_jax.core.rulebook import Rulebook, pool_rulebook
from ssconv_jax.core.sparse import SparseTensor

__all__ = ["avg_pool"]


def _pool_features(features, rulebook: Rulebook, divide: str):
    if features.ndim == 3:
        return jax.vmap(lambda f, rb: _pool_features(f, rb, divide))(features, rulebook)
    g = features.at[rulebook.neighbors].get(mode="fill", fill_value=0)  # (cap_out, W, C)
    total = jnp.sum(g, axis=1)
    if divide == "window":
        out = total / rulebook.num_offsets
    elif divide == "active":
        n = jnp.sum(rulebook.neighbors < rulebook.in_capacity, axis=1, keepdims=True)
        out = total / jnp.maximum(n, 1)
    else:
        raise ValueError(f"divide must be 'window' or 'active', got {divide!r}")
    return jnp.where(rulebook.out_mask[:, None], out, 0)


def avg_pool(
    st: SparseTensor,
    window: int = 2,
    stride: int = 2,
    *,
    rulebook: Rulebook | None = None,
    out_capacity: int | None = None,
    divide: str = "window",
) -> SparseTensor:
    """Average pooling; output sites are the blocks that hold an active input.

    ``divide="window"`` divides by window^3, i.e. exactly dense average pooling of the
    densified grid (what a dense ST-Conv network computes); ``"active"`` averages over active
    inputs only. Pooling acts channel-wise, so it is equivariant for any irreps; the default 2^3
    window with stride 2 keeps exactness under the 24 grid rotations on even-sized grids.
    """
    if rulebook is None:
        rulebook = pool_rulebook(st, window, stride, out_capacity=out_capacity)
    out = rulebook.output_tensor(_pool_features(st.features, rulebook, divide), st.irreps)
    return out.replace(overflow=out.overflow | st.overflow)
