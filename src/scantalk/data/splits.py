"""Published train / val / test split protocols, applied to any dataset by subject and sentence number.

Protocols (``docs/reference.md``, "Data"; FaceFormer's public data loader for the sentence ranges):

* ``scantalk`` (by subject, every sentence of each subject):

  - VOCAset: train FaceTalk_170728_03272_TA, 170904_00128, 170725_00137, 170915_00223, 170811_03274,
    170913_03279, 170904_03276, 170912_03278; val 170811_03275, 170908_03277; test 170809_00138, 170731_00024.
  - BIWI_6: train F1-F6, M1-M4; val F7, M5; test F8, M6.
  - Multiface: train 20171024, 20180226, 20180227, 20180406, 20180418, 20180426, 20180510, 20180927, 20190529;
    val 20190828, 20190521; test 20181017, 20180105.

* ``faceformer`` (FaceFormer / CodeTalker, subjects AND sentence ranges, sentence numbers 1-based, inclusive):

  - VOCAset: the same subjects as above; train subjects use sentences 1-40, val and test subjects sentences
    21-40 (sentences 1-20 of the val/test speakers are used by nobody).
  - BIWI (FaceFormer's original 23,370-vertex BIWI, subjects named as in BIWI_6): train, val and test all use
    subjects F2, F3, F4, M3, M4, M5, split by sentence: train 1-32, val 33-36, test 37-40.

* ``dataset``: the splits written in a generic dataset's ``dataset.json``.

* a JSON file ``{"train": {"subjects": [...], "sentences": [first, last]}, "val": ..., "test": ...}``
  (``sentences`` optional = all) loaded with :meth:`SplitProtocol.from_json`.

An empty split raises :class:`~scantalk.errors.DataError`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from scantalk.data.datasets import MixedPool
from scantalk.errors import DataError

__all__ = [
    "SplitProtocol",
    "PROTOCOLS",
    "SPLITS",
    "get_protocol",
    "split_names",
    "split_dataset",
    "select_split",
]

SPLITS = ("train", "val", "test")

_VOCA_TRAIN = (
    "FaceTalk_170728_03272_TA", "FaceTalk_170904_00128_TA", "FaceTalk_170725_00137_TA", "FaceTalk_170915_00223_TA",
    "FaceTalk_170811_03274_TA", "FaceTalk_170913_03279_TA", "FaceTalk_170904_03276_TA", "FaceTalk_170912_03278_TA",
)
_VOCA_VAL = ("FaceTalk_170811_03275_TA", "FaceTalk_170908_03277_TA")
_VOCA_TEST = ("FaceTalk_170809_00138_TA", "FaceTalk_170731_00024_TA")
_BIWI6 = {
    "train": ("F1", "F2", "F3", "F4", "F5", "F6", "M1", "M2", "M3", "M4"),
    "val": ("F7", "M5"),
    "test": ("F8", "M6"),
}
_MULTIFACE = {
    "train": ("20171024", "20180226", "20180227", "20180406", "20180418", "20180426", "20180510", "20180927",
              "20190529"),
    "val": ("20190828", "20190521"),
    "test": ("20181017", "20180105"),
}
_FACEFORMER_BIWI = ("F2", "F3", "F4", "M3", "M4", "M5")


@dataclass(frozen=True)
class SplitProtocol:
    """Which (subject, sentence) pairs belong to each split.

    Attributes:
        name: protocol name, for reports.
        subjects: split -> subjects in it.
        sentences: split -> inclusive 1-based (first, last) sentence-number range, or None (all sentences).
    """

    name: str
    subjects: dict[str, tuple[str, ...]]
    sentences: dict[str, tuple[int, int] | None] = field(default_factory=dict)

    def contains(self, split: str, subject: str, sentence: str | int | None) -> bool:
        """True when a sequence of ``subject`` / ``sentence`` is in ``split``."""
        if subject not in self.subjects.get(split, ()):
            return False
        rng = self.sentences.get(split)
        if rng is None:
            return True
        number = sentence if isinstance(sentence, int) else _sentence_number(sentence)
        return number is not None and rng[0] <= number <= rng[1]

    @classmethod
    def from_json(cls, path: str | Path) -> "SplitProtocol":
        """Read ``{"train": {"subjects": [...], "sentences": [a, b]}, ...}`` (sentences optional)."""
        p = Path(path)
        try:
            raw = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DataError(f"{p}: cannot read the split protocol ({exc})") from exc
        if not isinstance(raw, dict):
            raise DataError(f"{p}: a split protocol is a JSON object split -> {{subjects, sentences}}")
        subjects, sentences = {}, {}
        for split, spec in raw.items():
            if not isinstance(spec, dict) or not isinstance(spec.get("subjects"), list):
                raise DataError(f"{p}: split {split!r} needs a 'subjects' list")
            subjects[str(split)] = tuple(str(s) for s in spec["subjects"])
            rng = spec.get("sentences")
            if rng is not None:
                if not (isinstance(rng, list) and len(rng) == 2):
                    raise DataError(f"{p}: split {split!r}: 'sentences' must be [first, last]")
                rng = (int(rng[0]), int(rng[1]))
            sentences[str(split)] = rng
        return cls(p.stem, subjects, sentences)


def _sentence_number(sentence: str | None) -> int | None:
    import re

    if sentence is None:
        return None
    m = re.search(r"(\d+)$", str(sentence))
    return int(m.group(1)) if m else None


#: (protocol, dataset format) -> protocol
PROTOCOLS: dict[tuple[str, str], SplitProtocol] = {
    ("scantalk", "vocaset"): SplitProtocol(
        "scantalk-vocaset", {"train": _VOCA_TRAIN, "val": _VOCA_VAL, "test": _VOCA_TEST},
        {"train": None, "val": None, "test": None},
    ),
    ("scantalk", "biwi6"): SplitProtocol("scantalk-biwi6", dict(_BIWI6), {"train": None, "val": None, "test": None}),
    ("scantalk", "multiface"): SplitProtocol(
        "scantalk-multiface", dict(_MULTIFACE), {"train": None, "val": None, "test": None}
    ),
    ("faceformer", "vocaset"): SplitProtocol(
        "faceformer-vocaset", {"train": _VOCA_TRAIN, "val": _VOCA_VAL, "test": _VOCA_TEST},
        {"train": (1, 40), "val": (21, 40), "test": (21, 40)},
    ),
    ("faceformer", "biwi6"): SplitProtocol(
        "faceformer-biwi", {s: _FACEFORMER_BIWI for s in SPLITS},
        {"train": (1, 32), "val": (33, 36), "test": (37, 40)},
    ),
}
PROTOCOLS[("codetalker", "vocaset")] = PROTOCOLS[("faceformer", "vocaset")]
PROTOCOLS[("codetalker", "biwi6")] = PROTOCOLS[("faceformer", "biwi6")]


def _format_of(dataset: Any) -> str:
    fmt = getattr(dataset, "format", "") or ""
    return "vocaset" if fmt.startswith("vocaset") else fmt


def get_protocol(protocol: str | Path | SplitProtocol, dataset_format: str) -> SplitProtocol:
    """Resolve a protocol name (``scantalk``, ``faceformer``, ``codetalker``) or JSON file for a dataset format."""
    if isinstance(protocol, SplitProtocol):
        return protocol
    key = (str(protocol).lower(), "vocaset" if dataset_format.startswith("vocaset") else dataset_format)
    if key in PROTOCOLS:
        return PROTOCOLS[key]
    if str(protocol).endswith(".json"):
        return SplitProtocol.from_json(protocol)
    known = sorted({p for p, f in PROTOCOLS if f == key[1]})
    raise DataError(
        f"no split protocol {protocol!r} for {dataset_format!r} datasets"
        + (f" (known: {', '.join(known)}" + ", or a JSON file)" if known else " (use 'dataset' splits or a JSON file)")
    )


def split_names(dataset: Any, protocol: str | Path | SplitProtocol = "scantalk") -> dict[str, list[str]]:
    """split -> sequence names of ``dataset`` (a SequenceDataset) under ``protocol``.

    ``protocol="dataset"`` uses the splits written in a generic dataset's ``dataset.json``.
    """
    if protocol == "dataset":
        splits = getattr(dataset, "splits", None)
        if not splits:
            raise DataError(f"{getattr(dataset, 'root', dataset)}: the dataset defines no splits in dataset.json")
        present = set(dataset.names)
        return {s: [n for n in names if n in present] for s, names in splits.items()}
    proto = get_protocol(protocol, _format_of(dataset))
    return {
        split: [i.name for i in dataset.infos if proto.contains(split, i.subject, i.sentence)]
        for split in proto.subjects
    }


def _default_protocol(dataset: Any) -> str:
    return "dataset" if _format_of(dataset) == "generic" else "scantalk"


def select_split(dataset: Any, split: str, protocol: str | Path | SplitProtocol | None = None) -> Any:
    """The subset of ``dataset`` (a SequenceDataset or MixedPool) in ``split``.

    ``protocol=None`` uses ``scantalk`` for the published datasets and ``dataset`` for the generic layout.

    Raises:
        DataError: unknown split, or a split with no sequences (naming the dataset and protocol).
    """

    if isinstance(dataset, MixedPool):
        parts = [select_split_or_empty(d, split, protocol) for d in dataset.datasets]
        parts = [p for p in parts if len(p)]
        if not parts:
            raise DataError(f"split {split!r} is empty in every dataset of the pool")
        return MixedPool(parts)
    sub = select_split_or_empty(dataset, split, protocol)
    if len(sub) == 0:
        proto = protocol or _default_protocol(dataset)
        raise DataError(
            f"{getattr(dataset, 'root', dataset)}: split {split!r} of protocol {getattr(proto, 'name', proto)!r} "
            f"has no sequences (subjects present: {', '.join(dataset.subjects[:12])})"
        )
    return sub


def select_split_or_empty(dataset: Any, split: str, protocol: str | Path | SplitProtocol | None = None) -> Any:
    """Like :func:`select_split` for one dataset, but an empty split gives an empty subset."""
    names = split_names(dataset, protocol or _default_protocol(dataset))
    if split not in names:
        raise DataError(f"unknown split {split!r}; this protocol has {', '.join(names)}")
    return dataset.subset(names[split])


def split_dataset(
    dataset: Any, protocol: str | Path | SplitProtocol | None = None, splits: tuple[str, ...] = SPLITS
) -> dict[str, Any]:
    """split -> subset, for each of ``splits`` (DataError when any is empty)."""
    return {s: select_split(dataset, s, protocol) for s in splits}
