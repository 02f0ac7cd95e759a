"""SSConv: a sparse steerable convolution layer (parameters only; math in basis.py / conv.py),
and :func:`precompute_kernels`, which builds every SSConv's dense kernel once for inference.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from ssconv_jax.core.basis import DEFAULT_SIGMA, num_basis, steerable_kernel
from ssconv_jax.core.checks import as_irreps
from ssconv_jax.core.conv import DEFAULT_DATAFLOW, sparse_conv
from ssconv_jax.core.rulebook import Rulebook
from ssconv_jax.core.sparse import SparseTensor

#: Variable collection of precomputed dense kernels (see :func:`precompute_kernels`): one
#: ``kernel`` (s, s, s, in_dim, out_dim) per SSConv, at the SSConv's own path.
KERNELS = "kernels"


class SSConv(nn.Module):
    """Sparse steerable convolution ``st.irreps -> irreps_out``.

    Attributes:
      irreps_out: output feature type (e3nn Irreps or string).
      kernel_size: odd kernel size s (s^3 lattice).
      mode: "submanifold" (output sites = input sites) or "dilating".
      out_capacity: static row capacity of a dilating output (default: input capacity).
      parity: False = SO(3) basis (paper), True = O(3) (parity-respecting).
      band_limit, sigma: basis options (see basis.py).
      use_bias: learnable bias on 0e output channels (rotation invariant, so allowed).
      dataflow: see conv.py.

    Call with a SparseTensor (one sample or a stacked batch) and optionally a prebuilt
    ``rulebook`` shared across layers of a level. Weights ~ N(0, 1); the basis carries the
    fan-in scaling. The kernel is rebuilt from the weights at every call (never stale), unless
    the variables carry a :data:`KERNELS` collection (:func:`precompute_kernels`, for
    inference with fixed weights): then the stored kernel is used as it is.
    """

    irreps_out: object
    _: dataclasses.KW_ONLY
    kernel_size: int = 3
    mode: str = "submanifold"
    out_capacity: int | None = None
    parity: bool = False
    band_limit: Sequence[int] | None = None
    sigma: float = DEFAULT_SIGMA
    use_bias: bool = False
    dataflow: str = DEFAULT_DATAFLOW
    param_dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, st: SparseTensor, rulebook: Rulebook | None = None) -> SparseTensor:
        irreps_out = as_irreps(self.irreps_out, "irreps_out")
        kw = dict(band_limit=self.band_limit, parity=self.parity)
        n = num_basis(st.irreps, irreps_out, self.kernel_size, **kw)
        if self.has_variable("params", "weights"):
            have = self.get_variable("params", "weights").shape
            if have != (n,):
                raise ValueError(
                    f"st.irreps {st.irreps} does not fit this layer's weights {have}: it was "
                    f"initialised for other input irreps (-> {irreps_out})"
                )
        w = self.param("weights", nn.initializers.normal(1.0), (n,), self.param_dtype)
        shape = (self.kernel_size,) * 3 + (st.irreps.dim, irreps_out.dim)
        if self.has_variable(KERNELS, "kernel"):
            kernel = self.get_variable(KERNELS, "kernel")
            if kernel.shape != shape:
                raise ValueError(f"variables[{KERNELS!r}]: the stored kernel {kernel.shape} does "
                                 f"not fit this layer ({shape}); precompute it again")
        else:
            kernel = steerable_kernel(w, st.irreps, irreps_out, self.kernel_size,
                                      sigma=self.sigma, **kw)
            if self.is_mutable_collection(KERNELS) and not self.is_initializing():
                self.put_variable(KERNELS, "kernel", kernel)  # recorded by precompute_kernels
        out = sparse_conv(st, kernel, self.mode, self.out_capacity, rulebook=rulebook,
                          irreps_out=irreps_out, dataflow=self.dataflow)
        if self.use_bias:
            scalar = jnp.asarray([ir.l == 0 for mul, ir in irreps_out for _ in range(mul * ir.dim)])
            b = self.param("bias", nn.initializers.zeros, (irreps_out.dim,), self.param_dtype)
            out = out.with_features(out.features + jnp.where(scalar, b, 0))
        return out


def kernel_of(params, layer: SSConv, irreps_in) -> jax.Array:
    """The dense kernel (s, s, s, in_dim, out_dim) of an SSConv's params (for ST-Conv / plots)."""
    return steerable_kernel(params["weights"], irreps_in, layer.irreps_out, layer.kernel_size,
                            band_limit=layer.band_limit, parity=layer.parity, sigma=layer.sigma)


def precompute_kernels(module: nn.Module, variables, *args, **kwargs) -> dict:
    """``variables`` plus a :data:`KERNELS` collection holding every SSConv's dense kernel.

    Inference with fixed weights need not rebuild the kernels from the steerable basis at every
    call: ``module.apply(precompute_kernels(module, variables, *args, **kwargs), *args,
    **kwargs)`` gives the same outputs (to float rounding: the same ops, compiled apart) with
    the kernels read from the variables. ``args`` / ``kwargs`` are one call of the module (any
    input of the shapes it will see: only which layers run and their irreps matter, the
    values do not). The forward is traced once per (module, kwargs, input shapes) in a process
    (seconds for a pose network; later calls, e.g. after a checkpoint restore, reuse it) and
    only the kernels are computed (everything else is dead code to the compiler). Never use
    the result with other parameters (training updates them: a stored kernel does not follow).
    """
    if KERNELS in variables:
        variables = {k: v for k, v in variables.items() if k != KERNELS}
    return {**variables, KERNELS: _kernels_fn(module, **kwargs)(variables, *args)}


_KERNEL_FNS: dict = {}


def _kernels_fn(module: nn.Module, **kwargs):
    """The jitted ``(variables, *args) -> kernels collection`` of ``module.apply(..., **kwargs)``,
    one per (module, kwargs) so that jit's trace and compile caches are hit again."""

    def kernels(v, *a):
        _, state = module.apply(v, *a, mutable=[KERNELS], **kwargs)
        return state.get(KERNELS, {})

    try:
        key = (module, tuple(sorted(kwargs.items())))
        hash(key)
    except TypeError:  # unhashable options: no reuse
        return jax.jit(kernels)
    if key not in _KERNEL_FNS:
        _KERNEL_FNS[key] = jax.jit(kernels)
    return _KERNEL_FNS[key]
