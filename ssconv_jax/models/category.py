"""CategoryPoseNet: category-level 6D pose and 3D size (paper Sec. 4.2) and the tracking net.

    points + RGB --voxelise--> backbone --Tensor-to-Point--> per-point features
      --head 1--> (R1, t1), size s1 (metres, averaged), per-point NOCS
      --Feature-Steering at (R1, t1), points also divided by sigma = |s1|--> normalised frame
      --head 2--> (R2, t2, s2) in units of sigma;
    R = R1 R2,  t = t1 + sigma R1 t2,  s = sigma s2          (repeated n_iter times in eval)

Sizes are the 3D extents of the tight box (NOCS: ``s * scales`` of an sRT), positive by
construction (``size_ref * exp(mean of per-point log votes)``). NOCS coordinates are centred,
i.e. the published coord map minus 0.5.

With the equivariant head, rotating the input by Q rotates (R1, t1) and (R, t) by Q and leaves
sizes and NOCS predictions unchanged (exactly, for grid rotations): the size and NOCS votes are
0e outputs and stage 2 sees steered (invariant) features.

The tracking network (:func:`~ssconv_jax.models.configs.tracking_config`) is the same module in
one stage, fed with the
cloud already expressed in the previous frame's normalised box frame; its output is the
relative pose and size (see ``ssconv_jax.pipelines.tracking_task``).
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from ssconv_jax.core.reductions import masked_mean
from ssconv_jax.models.configs import CategoryPoseConfig
from ssconv_jax.models.encoder import PointEncoder, centroid
from ssconv_jax.models.heads import make_head, pose_from_votes
from ssconv_jax.models.steering import steering_of

__all__ = ["CategoryPoseNet"]

_N_SCALARS = 6  # per point: 3 log-size votes + 3 NOCS coordinates


def _size_nocs(scalars, valid, size_ref):
    """Per-point scalars (B, N, 6) -> size (B, 3) = size_ref (B, 3) * exp(masked mean of the
    first 3) and NOCS (B, N, 3) = the last 3."""
    mean = masked_mean(scalars[..., :3], valid, axis=1)
    return size_ref * jnp.exp(jnp.clip(mean, -5.0, 5.0)), scalars[..., 3:]


class CategoryPoseNet(nn.Module):
    """Call ``(points (B, N, 3), rgb (B, N, 3), valid (B, N), class_index (B,), train, n_iter)``.

    ``class_index`` indexes ``config.object_ids``. Returns a dict: R1 (B, 3, 3), t1 (B, 3),
    s1 (B, 3) metres, nocs1 (B, N, 3) (stage 1); R, t, s, nocs (final; nocs of the last stage, in
    the same centred NOCS units); overflow (B,) bool, n_dropped (B,), votes1 (B, N, 3, 3), rel1
    (B, N, 3) and voters1 (B, N) as in :class:`~ssconv_jax.models.instance.InstancePoseNet`.
    """

    config: CategoryPoseConfig
    _: dataclasses.KW_ONLY

    @nn.compact
    def __call__(self, points, rgb, valid, class_index, train: bool = True,
                 n_iter: int | None = None):
        cfg = self.config
        enc_cfg = cfg.encoder
        n_cls = len(cfg.object_ids)
        valid = jnp.asarray(valid, bool)

        enc = PointEncoder(enc_cfg, name="encoder")(points, rgb, valid, train=train)
        ok = enc.in_grid
        votes, scalars = make_head(cfg.head, enc.irreps, n_objects=n_cls, n_scalars=_N_SCALARS,
                                   name="head1")(enc.features, enc.rel, class_index, ok)
        R1, t1 = pose_from_votes(votes, enc.rel, enc.center, ok, enc_cfg.scale, cfg.head.votes)
        ref = jnp.asarray(cfg.size_refs)[class_index]  # (B, 3)
        s1, nocs1 = _size_nocs(scalars, ok, ref)
        overflow, dropped = enc.overflow, enc.n_dropped
        R, t, s, nocs = R1, t1, s1, nocs1
        if cfg.steering is not None:
            steering = steering_of(cfg, enc.level_irreps, name="steering")
            head2 = make_head(cfg.stage2_head, enc.irreps, n_objects=n_cls, n_scalars=_N_SCALARS,
                              name="head2")
            passes = (cfg.steering.n_iter if not train else 1) if n_iter is None else int(n_iter)
            unit = float(1 / np.sqrt(3))  # a normalised box (diagonal 1) is the stage-2 prior
            for _ in range(passes):
                R, t, s = (jax.lax.stop_gradient(x) for x in (R, t, s))
                ref_norm = jnp.linalg.norm(ref, axis=-1)
                sigma = jnp.clip(jnp.linalg.norm(s, axis=-1), cfg.sigma_clip[0] * ref_norm,
                                 cfg.sigma_clip[1] * ref_norm)[:, None]  # (B, 1)
                q, f2, ok2, ovf, drp = steering(enc.level_features, points / sigma[:, None], ok, R,
                                                t / sigma, train=train)
                cq = centroid(q, ok2)
                rel2 = (q - cq[:, None]) / cfg.steer_scale
                v2, sc2 = head2(f2, rel2, class_index, ok2)
                R2, t2 = pose_from_votes(v2, rel2, cq, ok2, cfg.steer_scale, cfg.stage2_head.votes)
                s2, nocs = _size_nocs(sc2, ok2, unit)
                R, t, s = R @ R2, t + sigma * jnp.einsum("bij,bj->bi", R, t2), sigma * s2
                overflow, dropped = overflow | ovf, dropped + drp
        return {"R1": R1, "t1": t1, "s1": s1, "nocs1": nocs1, "R": R, "t": t, "s": s,
                "nocs": nocs, "overflow": overflow, "n_dropped": dropped, "votes1": votes,
                "rel1": enc.rel, "voters1": ok}
