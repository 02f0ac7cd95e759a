"""Split codes of the synthetic generators' random streams.

Every generator seeds its streams with ``SeedSequence([seed, ..., SPLIT_CODE[split], ...])``, so
the train and test splits never share a stream (different poses, scenes and held-out shapes)
while staying reproducible per seed. The codes are part of the data: changing them changes every
generated file.
"""

from __future__ import annotations

__all__ = ["SPLITS", "SPLIT_CODE"]

#: the splits every synthetic generator writes
SPLITS = ("train", "test")
#: split name -> the word of the split in the generators' ``SeedSequence`` entropy
SPLIT_CODE = {"train": 0, "test": 1}
