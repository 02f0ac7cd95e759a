"""Gated activation (paper Sec. 3.3): ReLU on scalars, sigmoid gates on l > 0 fields."""

from __future__ import annotations

import e3nn_jax as e3nn
import jax
import jax.numpy as jnp

from ssconv_jax.core.checks import as_irreps

__all__ = ["gate", "gate_irreps", "split_gate_irreps"]


def split_gate_irreps(irreps) -> tuple[e3nn.Irreps, e3nn.Irreps]:
    """(scalars, gated) parts of a feature type: the l = 0 entries and the l > 0 entries."""
    irreps = as_irreps(irreps)
    scalars = e3nn.Irreps([(m, ir) for m, ir in irreps if ir.l == 0])
    gated = e3nn.Irreps([(m, ir) for m, ir in irreps if ir.l > 0])
    return scalars, gated


def gate_irreps(irreps) -> e3nn.Irreps:
    """What a convolution must emit so that ``gate`` yields ``irreps``: the scalars of
    ``irreps``, then one 0e gate per l > 0 field, then the l > 0 fields (in their order)."""
    scalars, gated = split_gate_irreps(irreps)
    n_gates = gated.num_irreps
    parts = list(scalars) + ([(n_gates, (0, 1))] if n_gates else []) + list(gated)
    return e3nn.Irreps(parts)


def gate(features, irreps_out) -> jax.Array:
    """Apply the gate to features laid out as ``gate_irreps(irreps_out)`` (..., dim_in).

    Returns (..., irreps_out.dim): ReLU(scalars), and each l > 0 field times the sigmoid of
    its own gate scalar. Zero rows stay zero (ReLU(0) = 0 and fields are zero).
    """
    irreps_out = as_irreps(irreps_out, "irreps_out")
    scalars, gated = split_gate_irreps(irreps_out)
    if list(irreps_out) != list(scalars) + list(gated):
        raise ValueError(f"irreps_out {irreps_out} must list its scalars before its l > 0 fields")
    expected = gate_irreps(irreps_out).dim
    if features.shape[-1] != expected:
        raise ValueError(
            f"gate for {irreps_out} needs {expected} input channels "
            f"(gate_irreps), got {features.shape[-1]}"
        )
    ns, ng = scalars.dim, gated.num_irreps
    s = jax.nn.relu(features[..., :ns])
    g = jax.nn.sigmoid(features[..., ns: ns + ng])
    f = features[..., ns + ng:]
    pieces, start, gi = [s], 0, 0
    for mul, ir in gated:
        block = f[..., start: start + mul * ir.dim].reshape(f.shape[:-1] + (mul, ir.dim))
        block = block * g[..., gi: gi + mul, None]
        pieces.append(block.reshape(f.shape[:-1] + (mul * ir.dim,)))
        start += mul * ir.dim
        gi += mul
    return jnp.concatenate(pieces, axis=-1)
