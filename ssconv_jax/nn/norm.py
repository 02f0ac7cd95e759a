"""SteerableBatchNorm: equivariant batch norm over active sites, running stats in batch_stats."""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from ssconv_jax.core.norm import field_statistics, normalize_fields
from ssconv_jax.core.sparse import SparseTensor


class SteerableBatchNorm(nn.Module):
    """Batch norm for steerable features (see norm.py for the statistics).

    Learned scale per field (all l) and bias per scalar channel. Running statistics live in
    the ``batch_stats`` collection; ``momentum`` follows flax (new = m * old + (1 - m) * batch;
    the original's PyTorch momentum 0.01 is m = 0.99). Call with ``use_running_average=True``
    in eval mode (then ``batch_stats`` need not be mutable).
    """

    use_running_average: bool | None = None
    momentum: float = 0.99
    epsilon: float = 1e-5

    @nn.compact
    def __call__(self, st: SparseTensor, use_running_average: bool | None = None) -> SparseTensor:
        use_ra = nn.merge_param("use_running_average", self.use_running_average,
                                use_running_average)
        irreps = st.irreps
        n_scalars = sum(mul for mul, ir in irreps if ir.l == 0)
        n_fields = irreps.num_irreps
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((n_scalars,)))
        ra_msq = self.variable("batch_stats", "msq", lambda: jnp.ones((n_fields,)))
        scale = self.param("scale", nn.initializers.ones, (n_fields,))
        bias = self.param("bias", nn.initializers.zeros, (n_scalars,))
        if use_ra:
            mean, msq = ra_mean.value, ra_msq.value
        else:
            mean, msq = field_statistics(st.features, st.mask, irreps)
            if not self.is_initializing():
                m = self.momentum
                ra_mean.value = m * ra_mean.value + (1 - m) * mean
                ra_msq.value = m * ra_msq.value + (1 - m) * msq
        out = normalize_fields(st.features, st.mask, irreps, mean.astype(st.features.dtype),
                               msq.astype(st.features.dtype), scale, bias, self.epsilon)
        return st.replace(features=out)
