"""Which instance-level layout a dataset root holds, and its reader for a split.

Two layouts are read (see notes/DATASETS.md):

- ``"bop"``: ``models/models_info.json`` and split folders of scenes
  (:class:`~ssconv_jax.data.readers.bop.BopDataset`);
- ``"densefusion"``: DenseFusion's ``Linemod_preprocessed``: ``models/models_info.yml`` and
  ``data/XX/`` object folders with ``train.txt`` / ``test.txt``
  (:class:`~ssconv_jax.data.readers.linemod.LinemodDataset`).

:func:`detect_layout` tells them apart by those files; :func:`open_object_dataset` opens a split
of either with the options that apply to it.
"""

from __future__ import annotations

import os

from ssconv_jax.data.io.errors import DatasetFormatError
from ssconv_jax.data.readers.bop import BopDataset
from ssconv_jax.data.readers.linemod import LinemodDataset
from ssconv_jax.data.sample import check_choice

__all__ = ["LAYOUTS", "MASK_SOURCES", "detect_layout", "open_object_dataset", "resolve_layout"]

#: the layouts a dataset root may have ("auto" detects which)
LAYOUTS = ("bop", "densefusion")
#: masks of a DenseFusion split: the annotated ones (data/XX/mask) or DenseFusion's segmentation
#: network's predictions (segnet_results/, the test masks of the paper's protocol)
MASK_SOURCES = ("gt", "segnet")


def _marks(root: str) -> dict[str, bool]:
    models = os.path.join(root, "models")
    return {"bop": os.path.isfile(os.path.join(models, "models_info.json")),
            "densefusion": os.path.isfile(os.path.join(models, "models_info.yml"))
            and os.path.isdir(os.path.join(root, "data"))}


def detect_layout(root) -> str:
    """``"bop"`` when ``root/models/models_info.json`` exists, ``"densefusion"`` when
    ``root/models/models_info.yml`` and ``root/data/`` do. DatasetFormatError naming ``root``
    when it holds neither (or both: then the layout must be given)."""
    root = os.fspath(root)
    if not os.path.isdir(root):
        raise DatasetFormatError(root, "dataset folder not found")
    found = [k for k, v in _marks(root).items() if v]
    if len(found) == 1:
        return found[0]
    if found:
        raise DatasetFormatError(root, "holds both a BOP models/models_info.json and a DenseFusion "
                                       "models/models_info.yml with data/; say which layout to "
                                       "read (--layout bop|densefusion)")
    raise DatasetFormatError(root, "neither a BOP dataset (models/models_info.json) nor DenseFusion's "
                                   "Linemod_preprocessed (models/models_info.yml and data/XX/)")


def resolve_layout(root, layout: str = "auto") -> str:
    """``layout`` itself, or the detected one for ``"auto"`` (ValueError naming ``layout``
    for another value)."""
    check_choice("layout", layout, ("auto", *LAYOUTS))
    return detect_layout(root) if layout == "auto" else layout


def open_object_dataset(root, split: str, layout: str = "auto", objects=None,
                        mask: str = "visib", mask_source: str = "gt", on_empty: str = "raise"):
    """The reader of one split of an instance-level dataset.

    Args:
        root: dataset root. split: BOP split folder, or DenseFusion "train" / "test".
        layout: "auto" (:func:`detect_layout`), "bop" or "densefusion".
        objects: object ids to read (None: BOP every annotated object, DenseFusion the
            protocol objects present).
        mask: BOP only: "visib" (mask_visib) or "full" (mask).
        mask_source: DenseFusion only: "gt" or "segnet" (:data:`MASK_SOURCES`); "segnet" with a
            BOP root is a ValueError naming ``mask_source``.
        on_empty: the readers' ``on_empty``.

    Returns:
        (reader, resolved layout): a :class:`BopDataset` or :class:`LinemodDataset`; either
        has ``index``, ``counts``, ``model()`` and ``symmetric_ids``.
    """
    layout = resolve_layout(root, layout)
    check_choice("mask_source", mask_source, MASK_SOURCES)
    if layout == "bop":
        if mask_source != "gt":
            raise ValueError(f"mask_source: {mask_source!r} applies to DenseFusion's "
                             f"Linemod_preprocessed layout; {os.fspath(root)} is a BOP dataset "
                             f"(its masks: mask='visib' or 'full')")
        return BopDataset(root, split, obj_ids=objects, mask=mask, on_empty=on_empty), layout
    if split not in ("train", "test"):
        raise ValueError(f"split: DenseFusion's layout has the splits 'train' and 'test' "
                         f"(data/XX/train.txt, test.txt), got {split!r}")
    return LinemodDataset(root, split, obj_ids=objects, mask_source=mask_source,
                          on_empty=on_empty), layout
