"""FieldDropout: drops whole irreducible fields, per (site, field) or per (sample, field)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.core.keys import encode_keys
from ssconv_jax.core.sparse import SparseTensor

DROPOUT_MODES = ("site", "sample")


class FieldDropout(nn.Module):
    """Zero whole fields (all 2l + 1 components at once) with probability ``rate`` and rescale
    by 1 / (1 - rate); a field's components are never split, so each site's features stay a
    valid steerable vector. Needs the ``dropout`` rng unless ``deterministic``.

    per: "site" (default, the original's): one draw per (site, field), seeded by the site's
    coordinate key, so the mask does not depend on the tensor's capacity or row order;
    "sample": one draw per (sample, field), broadcast over the sites — a dropped field is dropped
    everywhere, so the mask is rotation invariant and a training-mode forward pass stays exactly
    equivariant.
    """

    rate: float = 0.015
    deterministic: bool | None = None
    per: str = "site"

    @nn.compact
    def __call__(self, st: SparseTensor, deterministic: bool | None = None) -> SparseTensor:
        det = nn.merge_param("deterministic", self.deterministic, deterministic)
        if self.per not in DROPOUT_MODES:
            raise ValueError(f"FieldDropout.per: unknown {self.per!r}; choose one of {DROPOUT_MODES}")
        if det or self.rate == 0.0:
            return st
        batch = st.features.shape[:-2]
        fields = st.irreps.num_irreps
        rng = self.make_rng("dropout")
        if self.per == "sample":
            keep = jax.random.bernoulli(rng, 1.0 - self.rate, batch + (fields,))[..., None, :]
        else:
            keys = encode_keys(st.coords, st.mask, st.spatial_shape)  # batch + (cap,)
            sample = jnp.arange(int(np.prod(batch)), dtype=jnp.int32).reshape(batch)
            keys = jnp.broadcast_to(keys, keys.shape)
            sample = jnp.broadcast_to(sample[..., None], keys.shape)

            def draw(sample_id, key):
                k = jax.random.fold_in(jax.random.fold_in(rng, sample_id), key)
                return jax.random.bernoulli(k, 1.0 - self.rate, (fields,))

            flat = jax.vmap(draw)(sample.reshape(-1), keys.reshape(-1))
            keep = flat.reshape(keys.shape + (fields,))
        reps = jnp.asarray([ir.dim for mul, ir in st.irreps for _ in range(mul)])
        keep = jnp.repeat(keep, reps, axis=-1, total_repeat_length=st.irreps.dim)
        f = st.features * keep.astype(st.features.dtype) / (1.0 - self.rate)
        return st.replace(features=f)
