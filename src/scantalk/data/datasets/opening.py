"""Opening a dataset folder: the registry of layouts and the layout detection."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from scantalk.data.datasets.base import Check, SequenceDataset
from scantalk.data.datasets.biwi6 import Biwi6
from scantalk.data.datasets.generic import GenericDataset
from scantalk.data.datasets.multiface import Multiface
from scantalk.data.datasets.vocaset import VocasetFaceFormer, VocasetOfficial
from scantalk.errors import DataError

DATASET_FORMATS: dict[str, type[SequenceDataset]] = {
    "vocaset": VocasetFaceFormer,
    "vocaset-official": VocasetOfficial,
    "biwi6": Biwi6,
    "multiface": Multiface,
    "generic": GenericDataset,
}


def detect_format(root: str | Path) -> str:
    """Guess a dataset folder's layout from the files it holds (a key of :data:`DATASET_FORMATS`)."""
    r = Path(root)
    if (r / "dataset.json").is_file():
        return "generic"
    if (r / "data_verts.npy").is_file():
        return "vocaset-official"
    if (r / "vertices_npy").is_dir():
        return "vocaset"
    tdir = r / "templates"
    if (r / "vertices").is_dir() and tdir.is_dir():
        if any(tdir.glob("*.obj")):
            return "biwi6"
        if any(tdir.glob("*.ply")):
            return "multiface"
    raise DataError(
        f"{r}: cannot tell the dataset layout (expected dataset.json, data_verts.npy, vertices_npy/ or "
        "vertices/ + templates/); pass the format explicitly"
    )


def open_dataset(
    root: str | Path, format: str | None = None, *, check: Check = "quick", strict: bool = False, **kwargs: Any
) -> SequenceDataset:
    """Open a dataset folder in one of :data:`DATASET_FORMATS` (detected when ``format`` is None).

    ``kwargs`` go to the adapter (``faces_mesh=`` for VOCAset, ``fps=``, ``include_emotional=`` ...).
    """
    fmt = format or detect_format(root)
    if fmt not in DATASET_FORMATS:
        raise DataError(f"unknown dataset format {fmt!r}; known: {', '.join(DATASET_FORMATS)}")
    cls = DATASET_FORMATS[fmt]
    if fmt not in ("vocaset", "vocaset-official"):
        kwargs.pop("faces_mesh", None)
    return cls(root, check=check, strict=strict, **kwargs)
