"""Shared tiny pose-network fixtures (small grids so that the networks compile quickly)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.models.backbones import BackboneSpec
from ssconv_jax.models.configs import EncoderConfig, InstancePoseConfig
from ssconv_jax.models.instance import InstancePoseNet

TINY_SPEC = BackboneSpec("tiny", (((1, 1, 1, 1),), ((1, 1, 1, 1),), ((2, 2, 2, 2),)))
N_POINTS = 96


_ENCODER_KEYS = {f.name for f in __import__("dataclasses").fields(EncoderConfig)}


def nested(two_stage: bool = True, head: str | None = None, head_hidden=None, steer_levels=None,
           n_iter=None, steer_capacities=None, dilate_capacities=None, steer_head=None,
           **kw) -> dict:
    """Flat test shorthands -> the composed config's dict (encoder / head / steering parts)."""
    enc = {k: kw.pop(k) for k in list(kw) if k in _ENCODER_KEYS}
    d = dict(kw, encoder=enc)
    d["head"] = {k: v for k, v in (("kind", head), ("hidden", head_hidden)) if v is not None}
    if d["head"].get("kind", "equivariant") == "equivariant":
        d["head"]["products"] = 4  # tiny type products: the tests' networks compile faster
    steer = {k: v for k, v in (("levels", steer_levels), ("n_iter", n_iter),
                               ("capacities", steer_capacities),
                               ("dilate_capacities", dilate_capacities)) if v is not None}
    if steer_head is not None:
        steer["head"] = {"kind": steer_head, "hidden": (16,) if steer_head == "mlp" else None}
    d["steering"] = steer if two_stage else None
    return d


def tiny_config(**kw) -> InstancePoseConfig:
    base = dict(object_ids=(3, 7), backbone=TINY_SPEC, voxel_size=0.02, grid=16, n_points=N_POINTS,
                head_hidden=("8x0e + 4x1o",), dropout=0.0)
    base.update(kw)
    return InstancePoseConfig.from_dict(nested(**base))


def surface_cloud(seed: int, n: int = N_POINTS, center=(0.05, -0.02, 0.7)):
    """An asymmetric object surface (ellipsoid with a bump), points (n, 3), rgb (n, 3)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = d * np.array([0.09, 0.06, 0.04]) + 0.03 * np.exp(-8 * np.sum((d - [1, 0, 0]) ** 2, 1))[:, None] * d
    rgb = 0.5 + 0.4 * d[:, [1, 2, 0]]
    return (p + np.asarray(center)).astype(np.float32), rgb.astype(np.float32)


def batch_of(clouds, obj_index):
    pts = np.stack([c[0] for c in clouds])
    rgb = np.stack([c[1] for c in clouds])
    return pts, rgb, np.ones(pts.shape[:2], bool), np.asarray(obj_index, np.int32)


@functools.lru_cache(maxsize=None)
def tiny_net(head: str = "equivariant", two_stage: bool = True):
    """(net, variables, jitted eval apply) shared by the tests of one worker."""
    hidden = (16,) if head == "mlp" else ("8x0e + 4x1o",)
    return net_of(tiny_config(head=head, two_stage=two_stage, head_hidden=hidden))


@functools.lru_cache(maxsize=None)
def net_of(cfg: InstancePoseConfig):
    """(net, variables, jitted eval apply) of a config, initialised on two surface clouds."""
    net = InstancePoseNet(cfg)
    args = batch_of([surface_cloud(0), surface_cloud(1)], [0, 1])
    variables = jax.jit(lambda k: net.init({"params": k, "dropout": k}, *args, train=False))(
        jax.random.PRNGKey(0))
    apply = jax.jit(lambda v, p, r, m, o: net.apply(v, p, r, m, o, train=False))
    return net, variables, apply


def rotate_about_origin(points, R):
    return jnp.einsum("ij,bnj->bni", R, points)
