"""FieldDropout: drops whole irreducible fields (one Bernoulli draw per sample and field)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from ssconv_jax.core.sparse import SparseTensor


class FieldDropout(nn.Module):
    """Zero each field of each sample with probability ``rate`` and rescale by 1 / (1 - rate).

    One draw per (sample, field), broadcast over sites and the field's 2l + 1 components, so a
    dropped field is dropped everywhere: the mask is rotation invariant and the layer stays
    equivariant. Needs the ``dropout`` rng unless ``deterministic``.
    """

    rate: float = 0.015
    deterministic: bool | None = None

    @nn.compact
    def __call__(self, st: SparseTensor, deterministic: bool | None = None) -> SparseTensor:
        det = nn.merge_param("deterministic", self.deterministic, deterministic)
        if det or self.rate == 0.0:
            return st
        batch = st.features.shape[:-2]
        keep = jax.random.bernoulli(self.make_rng("dropout"), 1.0 - self.rate,
                                    batch + (st.irreps.num_irreps,))
        reps = jnp.asarray([ir.dim for mul, ir in st.irreps for _ in range(mul)])
        keep = jnp.repeat(keep, reps, axis=-1, total_repeat_length=st.irreps.dim)
        f = st.features * keep[..., None, :].astype(st.features.dtype) / (1.0 - self.rate)
        return st.replace(features=f)
