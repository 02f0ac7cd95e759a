"""InstancePoseNet: two-stage instance-level 6D pose estimation (paper Sec. 4.1).

    points + RGB --voxelise (64^3, centred on the centroid)--> SparseTensor
      --backbone--> feature levels --Tensor-to-Point--> per-point features   (models/encoder.py)
      --head 1--> (R1, t1)
      --Feature-Steering at (R1, t1)--> refined per-point features in the R1 frame
      --head 2--> residual (R2, t2);  R = R1 R2, t = t1 + R1 t2   (repeated n_iter times)

With the equivariant head the whole map is exactly equivariant under grid rotations of the
cloud about its centroid: rotating the input by Q gives (Q R, Q t) (see tests/models/test_instance.py).
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from ssconv_jax.core.rotations import compose_poses
from ssconv_jax.models.configs import InstancePoseConfig
from ssconv_jax.models.encoder import PointEncoder, centroid
from ssconv_jax.models.heads import make_head, pose_from_votes
from ssconv_jax.models.steering import steering_of

__all__ = ["InstancePoseNet"]


class InstancePoseNet(nn.Module):
    """Call ``(points (B, N, 3), rgb (B, N, 3), valid (B, N), obj_index (B,), train, n_iter)``.

    ``obj_index`` indexes ``config.object_ids``. Returns a dict: R1 (B, 3, 3), t1 (B, 3)
    (stage 1), R, t (final; = stage 1 without a second stage), overflow (B,) bool (some
    capacity was too small: results are not trustworthy), n_dropped (B,) points outside the grid,
    votes1 (B, N, 3, 3) stage-1 per-point votes [offset, a, b], rel1 (B, N, 3) the points
    relative to the centroid (in units of ``config.scale``; see heads.pose_from_votes) and
    voters1 (B, N) bool the points whose votes count (valid and inside the grid).
    """

    config: InstancePoseConfig
    _: dataclasses.KW_ONLY

    @nn.compact
    def __call__(self, points, rgb, valid, obj_index, train: bool = True, n_iter: int | None = None):
        cfg = self.config
        enc_cfg = cfg.encoder
        n_obj = len(cfg.object_ids)
        valid = jnp.asarray(valid, bool)

        enc = PointEncoder(enc_cfg, name="encoder")(points, rgb, valid, train=train)
        votes = make_head(cfg.head, enc.irreps, n_objects=n_obj, name="head1")(
            enc.features, enc.rel, obj_index, enc.in_grid)
        R1, t1 = pose_from_votes(votes, enc.rel, enc.center, enc.in_grid, enc_cfg.scale,
                                 cfg.head.votes)
        overflow, dropped = enc.overflow, enc.n_dropped
        R, t = R1, t1
        if cfg.steering is not None:
            steering = steering_of(cfg, enc.level_irreps, name="steering")
            head2 = make_head(cfg.stage2_head, enc.irreps, n_objects=n_obj, name="head2")
            passes = (cfg.steering.n_iter if not train else 1) if n_iter is None else int(n_iter)
            for _ in range(passes):
                q, f2, ok2, ovf, drp = steering(enc.level_features, points, enc.in_grid, R, t,
                                                train=train)
                cq = centroid(q, ok2)
                rel2 = (q - cq[:, None]) / enc_cfg.scale
                R2, t2 = pose_from_votes(head2(f2, rel2, obj_index, ok2), rel2, cq, ok2,
                                         enc_cfg.scale, cfg.stage2_head.votes)
                R, t = compose_poses(jax.lax.stop_gradient(R), jax.lax.stop_gradient(t), R2, t2)
                overflow, dropped = overflow | ovf, dropped + drp
        return {"R1": R1, "t1": t1, "R": R, "t": t, "overflow": overflow, "n_dropped": dropped,
                "votes1": votes, "rel1": enc.rel, "voters1": enc.in_grid}
