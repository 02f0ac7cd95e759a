"""Similarity fit of a NOCS map to its depth points: Umeyama inside RANSAC.

The rules are those of the data processing that the original SS-Conv, SPD (``lib/align.py``) and
DualPoseNet share (derived from NOCS's ``aligning.py``), re-implemented here:

* hypotheses: :func:`~ssconv_jax.data.readers.nocs.umeyama_similarity` of 5 correspondences
  drawn uniformly *with* replacement;
* inlier threshold: 0.1 x the source diameter (twice the largest distance of a NOCS point from
  the NOCS centroid), propagated to the target by the hypothesis' scale; a point is an inlier
  when its residual ``||dst - (s R src + t)||`` is strictly below it;
* the hypothesis with the largest inlier ratio wins (ties keep the earlier one); at most 128
  hypotheses, stopping after iteration i (0-based) once ``1 - (1 - r^5)^i > 0.99`` for the best
  ratio r;
* failure when the best ratio is below 0.1; otherwise the answer is Umeyama on the winner's
  inliers.

Differences, on purpose: the draws come from a seeded ``numpy.random.Generator`` (the original
uses the global unseeded generator), and a degenerate 5-point draw (e.g. repeated points) is
skipped instead of producing a meaningless hypothesis. With ``fixed_scale`` the final rotation
and translation are fitted for a given scale (REAL objects, whose metric size is known).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ssconv_jax.data.readers.nocs import umeyama_similarity

__all__ = ["RANSAC_CONFIDENCE", "RANSAC_INLIER_FRACTION", "RANSAC_MAX_ITER", "RANSAC_MIN_RATIO",
           "RANSAC_SAMPLE", "SimilarityFit", "SimilarityFitError", "ransac_similarity"]

RANSAC_MAX_ITER = 128
RANSAC_CONFIDENCE = 0.99
RANSAC_SAMPLE = 5
#: inlier threshold as a fraction of the source (NOCS) diameter
RANSAC_INLIER_FRACTION = 0.1
#: below this best inlier ratio the fit is a failure
RANSAC_MIN_RATIO = 0.1


class SimilarityFitError(ValueError):
    """The NOCS map does not fit the depth (too few inliers, or degenerate points)."""


@dataclass(frozen=True)
class SimilarityFit:
    """A fitted similarity ``dst ~ s R src + t``.

    sRT (4, 4) float64; scale s (dst units per src unit); inliers (N,) bool: the final fit's
    inliers (residual below its threshold); ransac_ratio: the best hypothesis' inlier ratio;
    inlier_ratio: the final fit's; rms_inliers / rms_all: RMS residual over its inliers / over
    every point (dst units); iterations: hypotheses drawn.
    """

    sRT: np.ndarray
    scale: float
    inliers: np.ndarray
    ransac_ratio: float
    inlier_ratio: float
    rms_inliers: float
    rms_all: float
    iterations: int


def _residuals(sRT: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    return np.linalg.norm(dst - (src @ sRT[:3, :3].T + sRT[:3, 3]), axis=1)


def _with_scale(src: np.ndarray, dst: np.ndarray, scale: float) -> np.ndarray:
    """Umeyama's rotation (it does not depend on the scale) with a given scale; t follows."""
    sRT = umeyama_similarity(src, dst)
    R = sRT[:3, :3] / np.cbrt(np.linalg.det(sRT[:3, :3]))
    out = np.eye(4)
    out[:3, :3] = scale * R
    out[:3, 3] = dst.mean(0) - scale * R @ src.mean(0)
    return out


def ransac_similarity(src, dst, rng: np.random.Generator, *, max_iter: int = RANSAC_MAX_ITER,
                      confidence: float = RANSAC_CONFIDENCE,
                      inlier_fraction: float = RANSAC_INLIER_FRACTION,
                      min_ratio: float = RANSAC_MIN_RATIO,
                      fixed_scale: float | None = None) -> SimilarityFit:
    """Fit ``dst ~ s R src + t`` robustly (rules in the module docstring).

    Args:
        src: (N, 3) centred NOCS coordinates (coord - 0.5) of an instance's pixels.
        dst: (N, 3) the same pixels back-projected (camera frame, e.g. metres).
        rng: numpy Generator of the draws.
        fixed_scale: the known scale (e.g. the object's metric box diagonal): the final fit
            keeps it (the hypotheses still fit their own).

    Raises: SimilarityFitError (fewer than 5 points, degenerate points, best inlier ratio
    below ``min_ratio``).
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"src, dst: expected two (N, 3) arrays, got {src.shape}, {dst.shape}")
    n = len(src)
    if n < RANSAC_SAMPLE:
        raise SimilarityFitError(f"{n} points; a similarity fit needs at least {RANSAC_SAMPLE}")
    threshold = inlier_fraction * 2.0 * np.linalg.norm(src - src.mean(0), axis=1).max()
    best_ratio, best_idx, it = 0.0, np.arange(n), 0
    for it in range(max_iter):
        idx = rng.integers(0, n, size=RANSAC_SAMPLE)
        try:
            hyp = umeyama_similarity(src[idx], dst[idx])
        except ValueError:  # a degenerate draw (repeated or collinear points): no hypothesis
            continue
        s = np.cbrt(np.linalg.det(hyp[:3, :3]))
        inl = np.flatnonzero(_residuals(hyp, src, dst) < s * threshold)
        if len(inl) / n > best_ratio:
            best_ratio, best_idx = len(inl) / n, inl
        if 1.0 - (1.0 - best_ratio ** RANSAC_SAMPLE) ** it > confidence:
            break
    if best_ratio < min_ratio:
        raise SimilarityFitError(f"best inlier ratio {best_ratio:.3f} is below {min_ratio} "
                                 "(the NOCS map does not fit the depth)")
    try:
        if fixed_scale is None:
            sRT = umeyama_similarity(src[best_idx], dst[best_idx])
        else:
            sRT = _with_scale(src[best_idx], dst[best_idx], float(fixed_scale))
    except ValueError as exc:
        raise SimilarityFitError(f"inliers are degenerate: {exc}") from None
    scale = float(np.cbrt(np.linalg.det(sRT[:3, :3])))
    res = _residuals(sRT, src, dst)
    inliers = res < scale * threshold
    rms_in = float(np.sqrt(np.mean(res[inliers] ** 2))) if inliers.any() else float("nan")
    return SimilarityFit(sRT=sRT, scale=scale, inliers=inliers, ransac_ratio=float(best_ratio),
                         inlier_ratio=float(inliers.mean()), rms_inliers=rms_in,
                         rms_all=float(np.sqrt(np.mean(res ** 2))), iterations=it + 1)
