"""Several datasets (different topologies and fps) as one list of sequences."""

from __future__ import annotations

import copy
from collections.abc import Iterator

import numpy as np

from scantalk.data.datasets.base import Sequence, SequenceDataset, SequenceInfo
from scantalk.errors import DataError


class MixedPool:
    """Several datasets (different topologies and fps) as one list of sequences.

    Names are qualified as ``"<dataset>/<sequence>"``; ``Sequence.topology`` keys stay distinct per neutral
    mesh, so the trainer computes operators once per key (see :meth:`neutrals`).
    """

    def __init__(self, datasets: list[SequenceDataset]):
        if not datasets:
            raise DataError("MixedPool: no datasets given")
        names = [d.name for d in datasets]
        if len(set(names)) != len(names):
            raise DataError(f"MixedPool: dataset names must be distinct, got {names}")
        self.datasets = list(datasets)
        self._offsets = np.cumsum([0] + [len(d) for d in self.datasets])
        if self._offsets[-1] == 0:
            raise DataError("MixedPool: every dataset is empty")

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def _locate(self, index: int) -> tuple[SequenceDataset, int]:
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(f"MixedPool index {index} out of range (0..{len(self) - 1})")
        k = int(np.searchsorted(self._offsets, index, side="right") - 1)
        return self.datasets[k], index - int(self._offsets[k])

    def __getitem__(self, key: int | str) -> Sequence:
        if isinstance(key, str):
            key = self.names.index(key)
        ds, local = self._locate(key)
        return ds[local]

    def try_get(self, key: int | str) -> Sequence | None:
        if isinstance(key, str):
            key = self.names.index(key)
        ds, local = self._locate(key)
        return ds.try_get(local)

    def __iter__(self) -> Iterator[Sequence]:
        for ds in self.datasets:
            yield from ds

    @property
    def names(self) -> list[str]:
        return [f"{d.name}/{n}" for d in self.datasets for n in d.names]

    @property
    def infos(self) -> list[SequenceInfo]:
        return [i for d in self.datasets for i in d.infos]

    @property
    def skipped(self) -> list[tuple[str, str]]:
        return [(f"{d.name}/{n}", r) for d in self.datasets for n, r in d.skipped]

    @property
    def subjects(self) -> list[str]:
        return [s for d in self.datasets for s in d.subjects]

    def subset(self, names: list[str] | set[str]) -> "MixedPool":
        """A pool of the sequences named ``"<dataset>/<sequence>"`` in ``names`` (unknown names ignored)."""
        wanted = set(names)
        parts = [d.subset([n for n in d.names if f"{d.name}/{n}" in wanted]) for d in self.datasets]
        pool = copy.copy(self)
        pool.datasets = parts
        pool._offsets = np.cumsum([0] + [len(d) for d in parts])
        return pool

    def neutrals(self) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
        """Every topology key of every dataset -> (template float64, faces)."""
        out: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
        for d in self.datasets:
            out.update(d.neutrals())
        return out

    def __repr__(self) -> str:
        return f"MixedPool({', '.join(repr(d) for d in self.datasets)})"
