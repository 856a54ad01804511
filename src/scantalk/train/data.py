"""The trainer's data wrapping: configured datasets -> splits of lazily loaded sequences ->
checked per-step samples, read by DataLoader workers (a bad sequence becomes a skip record).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from scantalk.data.datasets import open_dataset
from scantalk.data.splits import select_split_or_empty
from scantalk.errors import DataError, ScanTalkError
from scantalk.train.config import DatasetSpec

__all__ = ["SplitData", "LazyItem", "SequenceDataset", "sequence_to_sample", "load_dataset_splits", "make_loader",
           "array_sha"]


@dataclass
class SplitData:
    """The sequences of one split: ``items[i]`` loads sequence i (a ``Sequence`` record)."""

    items: Sequence[Any]
    datasets: list[str] = field(default_factory=list)  # dataset label of each item


def _field(seq: Any, name: str) -> Any:
    if isinstance(seq, dict):
        return seq[name]
    return getattr(seq, name)


def sequence_to_sample(seq: Any, label: str) -> dict[str, Any]:
    """A ``Sequence`` record -> the plain dict a training step consumes (checked)."""
    name = str(_field(seq, "name"))
    audio = np.array(_field(seq, "audio"), dtype=np.float32).reshape(-1)  # copies: writable, not mmap
    template = np.array(_field(seq, "template"), dtype=np.float32)
    vertices = np.array(_field(seq, "vertices"), dtype=np.float32)
    faces = _field(seq, "faces")
    faces = None if faces is None else np.asarray(faces, dtype=np.int64)
    if template.ndim != 2 or template.shape[1] != 3:
        raise DataError(f"{label}/{name}: template must be (V, 3), got {template.shape}")
    if vertices.ndim != 3 or vertices.shape[1:] != template.shape:
        raise DataError(f"{label}/{name}: vertices {vertices.shape} do not match the template {template.shape}")
    if vertices.shape[0] < 1:
        raise DataError(f"{label}/{name}: the sequence has no frames")
    if not (np.isfinite(vertices).all() and np.isfinite(template).all()):
        raise DataError(f"{label}/{name}: NaN or infinite vertex positions")
    if audio.size == 0 or not np.isfinite(audio).all():
        raise DataError(f"{label}/{name}: empty audio or NaN/inf samples")
    return {
        "name": name,
        "dataset": label,
        "subject": str(_field(seq, "subject")),
        "topology": str(_field(seq, "topology")),
        "fps": float(_field(seq, "fps")),
        "audio": audio,
        "template": template,
        "faces": faces,
        "vertices": vertices,
    }


class SequenceDataset(torch.utils.data.Dataset):
    """Reads sequences in DataLoader workers; a bad sequence becomes a skip record, not a crash."""

    def __init__(self, split: SplitData, order: Sequence[int]) -> None:
        self.split = split
        self.order = list(order)

    def __len__(self) -> int:
        return len(self.order)

    def __getitem__(self, i: int) -> dict[str, Any]:
        idx = self.order[i]
        label = self.split.datasets[idx] if self.split.datasets else "data"
        try:
            item = self.split.items[idx]
            if isinstance(item, LazyItem):
                item = item.load()
            sample = sequence_to_sample(item, label)
        except ScanTalkError as exc:
            return {"skip": str(exc), "index": idx, "dataset": label, "name": item_name(self.split.items[idx], idx)}
        sample["index"] = idx
        return sample


class LazyItem:
    """Position ``index`` of a lazy dataset; ``load()`` reads the Sequence (in a worker)."""

    __slots__ = ("dataset", "index")

    def __init__(self, dataset: Any, index: int) -> None:
        self.dataset = dataset
        self.index = index

    def load(self) -> Any:
        return self.dataset[self.index]


def item_name(item: Any, idx: int) -> str:
    """A sequence's name for messages, without loading it."""
    if isinstance(item, LazyItem):
        try:
            return str(item.dataset.names[item.index])
        except (AttributeError, IndexError, TypeError):
            return f"#{item.index}"
    name = getattr(item, "name", None)
    return str(name) if name is not None else f"#{idx}"


def identity_collate(item: Any) -> Any:
    """The DataLoader's collate function: one sequence per step, no batching."""
    return item


def load_dataset_splits(spec: DatasetSpec, max_sequences: int = 0) -> dict[str, Any]:
    """The train / val / test sequences of one configured dataset (lazy subsets).

    Opens the dataset with :func:`scantalk.data.datasets.open_dataset` and splits it with
    :mod:`scantalk.data.splits` (``spec.split`` empty = the dataset's default protocol;
    ``all`` = every sequence in train).

    Returns:
        ``{"train": ds, "val": ds, "test": ds}``: indexable datasets whose ``[i]`` loads a
        ``Sequence`` (and raises DataError naming the file on bad data); ``val`` / ``test``
        may be empty.

    Raises:
        DataError: a missing or inconsistent dataset, or an unknown protocol.
    """
    kwargs = dict(spec.options)
    if spec.name:
        kwargs["name"] = spec.name
    ds = open_dataset(spec.root, None if spec.kind == "auto" else spec.kind, check=spec.check, **kwargs)
    if spec.split == "all":
        out: dict[str, Any] = {"train": ds, "val": ds.subset([]), "test": ds.subset([])}
    else:
        protocol = spec.split or None
        out = {k: select_split_or_empty(ds, k, protocol) for k in ("train", "val", "test")}
    if max_sequences > 0:
        out = {k: (v.subset(v.names[:max_sequences]) if len(v) > max_sequences else v) for k, v in out.items()}
    return out


def make_loader(split: SplitData, order: Sequence[int], *, seed: int, num_workers: int) -> torch.utils.data.DataLoader:
    """A DataLoader over ``split.items[order]``: one sequence per step (no batching), read in
    ``num_workers`` worker processes, in the given order (the shuffling is ``order``'s)."""
    g = torch.Generator()
    g.manual_seed(seed)
    return torch.utils.data.DataLoader(
        SequenceDataset(split, order),
        batch_size=None,
        shuffle=False,
        num_workers=num_workers,
        collate_fn=identity_collate,
        generator=g,
        persistent_workers=False,
        prefetch_factor=2 if num_workers > 0 else None,
    )


def array_sha(*arrays: np.ndarray) -> str:
    h = hashlib.sha1()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()
