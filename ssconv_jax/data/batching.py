"""Fixed-size point sets and fixed-shape batches of :class:`ObjectSample`, so that a jitted
step compiles once.

Randomness always comes from a ``numpy.random.Generator`` passed in (or built from an explicit
seed); the global numpy state is never used.

A batch is a dict of numpy arrays::

    points (B, N, 3) float32   rgb (B, N, 3) float32   n_valid (B,) int32
    R (B, 3, 3) float32        t (B, 3) float32         K (B, 3, 3) float32
    model_points (B, M, 3) float32   diameter (B,) float32   symmetric (B,) bool
    obj_id, scene_id, im_id, gt_id (B,) int32            valid (B,) bool

``n_valid`` counts the distinct observed points: rows ``[:n_valid]`` are distinct, later rows
repeat them (sampling with replacement when the cloud has fewer than N points). ``valid`` is
False only for the padding rows of a last, incomplete batch (``drop_last=False``).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np

from ssconv_jax.data.sample import EmptySampleError, ObjectSample

BATCH_KEYS = ("points", "rgb", "n_valid", "R", "t", "K", "model_points", "diameter",
              "symmetric", "obj_id", "scene_id", "im_id", "gt_id", "valid")


def epoch_batch(seed: int, step: int, n_samples: int, batch_size: int):
    """Sample indices and a point-sampling rng of training step ``step``, a pure function of it
    (so a resumed run sees the same data): epoch e = step // (n_samples // batch_size) shuffles
    the samples with SeedSequence([seed, e]); batch b of it draws with SeedSequence([seed, e, b]).
    Returns (ids (batch_size,) int, numpy Generator)."""
    epoch, b = divmod(int(step), n_samples // batch_size)
    order = np.random.default_rng(np.random.SeedSequence([seed, epoch])).permutation(n_samples)
    rng = np.random.default_rng(np.random.SeedSequence([seed, epoch, b]))
    return order[b * batch_size:(b + 1) * batch_size], rng


def choose_indices(n_available: int, n: int, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """``n`` row indices into ``n_available`` rows and the number of distinct ones.

    Without replacement when there are enough rows; otherwise every row once (shuffled) followed
    by rows drawn with replacement.
    """
    if n_available <= 0:
        raise ValueError("n_available: cannot sample from an empty point set")
    if n <= 0:
        raise ValueError(f"n: must be > 0, got {n}")
    if n_available >= n:
        return rng.choice(n_available, size=n, replace=False), n
    extra = rng.integers(0, n_available, size=n - n_available)
    return np.concatenate([rng.permutation(n_available), extra]), n_available


def make_example(sample: ObjectSample, rng: np.random.Generator, n_points: int = 1024,
                 n_model_points: int = 500) -> dict:
    """One fixed-size example (the per-sample slice of a batch, without the batch axis)."""
    idx, n_valid = choose_indices(len(sample.points), n_points, rng)
    midx, _ = choose_indices(len(sample.model_points), n_model_points, rng)
    return {
        "points": np.asarray(sample.points, np.float32)[idx],
        "rgb": np.asarray(sample.rgb, np.float32)[idx],
        "n_valid": np.int32(n_valid),
        "R": np.asarray(sample.R, np.float32),
        "t": np.asarray(sample.t, np.float32),
        "K": np.asarray(sample.K, np.float32),
        "model_points": np.asarray(sample.model_points, np.float32)[midx],
        "diameter": np.float32(sample.diameter),
        "symmetric": np.bool_(sample.symmetric),
        "obj_id": np.int32(sample.obj_id),
        "scene_id": np.int32(sample.scene_id),
        "im_id": np.int32(sample.im_id),
        "gt_id": np.int32(sample.gt_id),
        "valid": np.bool_(True),
    }


def collate(examples: Sequence[dict]) -> dict:
    """Stack examples of :func:`make_example` into a batch dict."""
    if not examples:
        raise ValueError("examples: empty")
    return {k: np.stack([e[k] for e in examples]) for k in BATCH_KEYS}


def load_samples(dataset, skip_empty: bool = True) -> list[ObjectSample]:
    """Read every sample of a dataset into memory (skipping empty masks unless told not to)."""
    out = []
    for i in range(len(dataset)):
        try:
            out.append(dataset[i])
        except EmptySampleError:
            if not skip_empty:
                raise
    return out


class BatchIterator:
    """Shuffled fixed-shape batches over a sequence of samples, epoch after epoch.

    Args:
        samples: anything with ``len`` and integer indexing returning :class:`ObjectSample`
            (a list from :func:`load_samples`, or a reader such as ``BopDataset``).
        batch_size: B.
        n_points, n_model_points: N and M of the batch arrays.
        seed: epoch ``e`` uses ``SeedSequence([seed, e])`` for its order and point draws, so
            any epoch can be regenerated on its own.
        shuffle: shuffle the order every epoch.
        drop_last: drop the last incomplete batch; otherwise pad it (``valid`` False) so that
            every batch has the same shape.
    """

    def __init__(self, samples, batch_size: int, n_points: int = 1024,
                 n_model_points: int = 500, seed: int = 0, shuffle: bool = True,
                 drop_last: bool = True):
        if batch_size <= 0:
            raise ValueError(f"batch_size: must be > 0, got {batch_size}")
        if len(samples) == 0:
            raise ValueError("samples: empty")
        if drop_last and len(samples) < batch_size:
            raise ValueError(f"batch_size: {batch_size} > number of samples {len(samples)} "
                             "with drop_last=True gives no batch")
        self.samples = samples
        self.batch_size = int(batch_size)
        self.n_points = int(n_points)
        self.n_model_points = int(n_model_points)
        self.seed = int(seed)
        self.shuffle = shuffle
        self.drop_last = drop_last

    def __len__(self) -> int:
        """Batches per epoch."""
        n = len(self.samples)
        return n // self.batch_size if self.drop_last else -(-n // self.batch_size)

    def epoch(self, epoch: int) -> Iterator[dict]:
        """The batches of epoch ``epoch`` (deterministic given seed and epoch)."""
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, int(epoch)]))
        n = len(self.samples)
        order = rng.permutation(n) if self.shuffle else np.arange(n)
        for b in range(len(self)):
            ids = order[b * self.batch_size:(b + 1) * self.batch_size]
            examples = [make_example(self.samples[int(i)], rng, self.n_points,
                                     self.n_model_points) for i in ids]
            for j in range(self.batch_size - len(examples)):  # pad the last batch
                pad = dict(examples[j % len(ids)])
                pad["valid"] = np.bool_(False)
                examples.append(pad)
            yield collate(examples)

    def __iter__(self) -> Iterator[dict]:
        """Batches forever, epoch 0, 1, 2, ..."""
        e = 0
        while True:
            yield from self.epoch(e)
            e += 1
