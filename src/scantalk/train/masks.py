"""Lip and upper-face vertex ids for the trainer's lip loss and validation metrics, per dataset.

Per dataset label: the masks given to the trainer, else the configured / published mask files
(:mod:`scantalk.data.masks`), else regions derived on the sequence's neutral mesh
(:mod:`scantalk.geometry.regions`), computed once per topology.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import numpy as np

from scantalk.data.masks import find_dataset_masks, read_vertex_mask
from scantalk.errors import DataError, ScanTalkError
from scantalk.geometry.regions import lip_and_upper_regions
from scantalk.train.config import DatasetSpec

log = logging.getLogger(__name__)

MaskPair = tuple[np.ndarray | None, np.ndarray | None]


class DatasetMasks:
    """Resolves (lip_idx, upper_idx) int64 vertex ids for a training sample (None when unknown).

    Args:
        datasets: the configured datasets (mask files, roots and kinds).
        given: ``{dataset_label: (lip | None, upper | None)}`` overriding the files.
        verbose: log where the masks come from (rank 0).
    """

    def __init__(self, datasets: Sequence[DatasetSpec], given: dict[str, MaskPair] | None = None,
                 *, verbose: bool = True) -> None:
        self.datasets = list(datasets)
        self.given = dict(given or {})
        self.verbose = verbose
        self._files: dict[str, MaskPair] = {}
        self._derived: dict[str, MaskPair] = {}

    def for_dataset(self, label: str) -> MaskPair:
        """The masks of a dataset from the given ones or its (configured / published) files."""
        if label in self.given:
            return self.given[label]
        if label in self._files:
            return self._files[label]
        spec = next((d for d in self.datasets if d.label == label), None)
        lip = upper = None
        if spec is not None:
            lip_path, upper_path = spec.lip_mask or None, spec.upper_mask or None
            if lip_path is None or upper_path is None:
                found_lip, found_upper = find_dataset_masks(spec.root, spec.kind)
                lip_path = lip_path or found_lip
                upper_path = upper_path or found_upper
            lip = read_vertex_mask(lip_path) if lip_path else None
            upper = read_vertex_mask(upper_path) if upper_path else None
            if self.verbose and (lip_path or upper_path):
                log.info("%s: lip mask %s, upper-face mask %s", label, lip_path or "(derived)", upper_path or "(derived)")
        self._files[label] = (lip, upper)
        return self._files[label]

    def for_sample(self, sample: dict[str, Any]) -> MaskPair:
        """Lip and upper-face vertex ids of a sample's topology (files first, derived for what is missing).

        Raises:
            DataError: a mask file's ids do not fit the sample's vertex count.
        """
        lip, upper = self.for_dataset(sample["dataset"])
        V = sample["template"].shape[0]
        for arr, what in ((lip, "lip_mask"), (upper, "upper_mask")):
            if arr is not None and arr.size and int(arr.max()) >= V:
                raise DataError(
                    f"{sample['dataset']}: {what} has vertex id {int(arr.max())} but the sequence "
                    f"{sample['name']} has only {V} vertices (wrong mask file for this topology?)"
                )
        if lip is not None and upper is not None:
            return lip, upper
        key = f"{sample['dataset']}/{sample['topology']}/{V}"
        if key not in self._derived:
            auto: MaskPair = (None, None)
            if sample["faces"] is not None:
                try:
                    a_lip, a_up = lip_and_upper_regions(sample["template"].astype(np.float64), sample["faces"])
                    auto = (np.asarray(a_lip, dtype=np.int64), np.asarray(a_up, dtype=np.int64))
                    if self.verbose:
                        log.info("%s: no mask file given; lip/upper-face regions derived automatically", key)
                except (ScanTalkError, ValueError) as exc:
                    log.warning("%s: cannot derive lip/upper-face regions (%s): LVE/FDD skipped", key, exc)
            self._derived[key] = auto
        a_lip, a_up = self._derived[key]
        return (lip if lip is not None else a_lip), (upper if upper is not None else a_up)
