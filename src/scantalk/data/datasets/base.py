"""The dataset record (:class:`Sequence`), the index entry (:class:`SequenceInfo`), the lazy indexed
:class:`SequenceDataset` every layout builds on, and the checks they share (array shapes from ``.npy``
headers, finiteness, audio duration against ``frames / fps``).
"""

from __future__ import annotations

import copy
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from scantalk.constants import SAMPLE_RATE
from scantalk.errors import AudioError, DataError, MeshError, ScanTalkError
from scantalk.geometry.io import read_mesh

log = logging.getLogger("scantalk.data.datasets")

Check = Literal["quick", "full"]

#: audio duration / (frames / fps) outside this range is reported as an fps mismatch
DURATION_RATIO_RANGE = (0.6, 1.6)


@dataclass(eq=False)
class Sequence:
    """One speech-driven animation with its ground truth.

    Attributes:
        name: sequence name, unique inside its dataset (e.g. ``FaceTalk_170725_00137_TA_sentence01``).
        dataset: dataset name (``vocaset``, ``biwi6``, ``multiface`` or the generic dataset's name).
        subject: the speaker / identity (splits are made by subject).
        topology: key of the neutral mesh; sequences with the same key share surface operators.
        fps: frame rate of ``vertices`` (frames per second), after any subsampling.
        audio: (N,) float32 mono in [-1, 1] at 16 kHz.
        template: (V, 3) float32 neutral mesh in metres (the VOCA frame for the published datasets).
        faces: (F, 3) int64 triangles of the neutral mesh, or ``None`` (point cloud).
        vertices: (T, V, 3) float32 ground-truth positions in metres, same vertex order as ``template``.
        sentence: sentence / take identifier inside the subject (``sentence01``, ``01``, ...).
        meta: extra information (source files, the generic layout's free keys such as ``phonemes``).
    """

    name: str
    dataset: str
    subject: str
    topology: str
    fps: float
    audio: np.ndarray
    template: np.ndarray
    faces: np.ndarray | None
    vertices: np.ndarray
    sentence: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        """T, the number of ground-truth frames."""
        return int(self.vertices.shape[0])

    @property
    def num_vertices(self) -> int:
        """V, the number of vertices of the neutral mesh."""
        return int(self.template.shape[0])

    @property
    def duration(self) -> float:
        """Audio duration in seconds."""
        return float(self.audio.shape[0]) / SAMPLE_RATE

    @property
    def displacements(self) -> np.ndarray:
        """(T, V, 3) float32 ground truth minus neutral, in metres."""
        return self.vertices - self.template[None]


@dataclass
class SequenceInfo:
    """What the index knows about a sequence before loading it (cheap)."""

    name: str
    subject: str
    sentence: str
    topology: str
    fps: float
    num_frames: int
    num_vertices: int
    sources: dict[str, Any] = field(default_factory=dict)


def read_neutral_mesh(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(vertices (V,3) f64, faces (F,3) i64 | None) of a mesh file; DataError naming it when unreadable."""
    try:
        mesh = read_mesh(path)
    except (MeshError, OSError) as exc:
        raise DataError(f"{path}: cannot read the neutral mesh: {exc}") from exc
    faces = None if mesh.is_point_cloud else mesh.faces
    return mesh.vertices, faces


def npy_shape(path: Path) -> tuple[int, ...]:
    """Shape of a .npy file from its header (no data read)."""
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except Exception as exc:
        raise DataError(f"{path}: not a readable .npy array ({exc})") from exc
    return tuple(int(s) for s in arr.shape)


def as_tv3(arr: np.ndarray, num_vertices: int, source: str) -> np.ndarray:
    """(T, V*3) or (T, V, 3) -> (T, V, 3) view; DataError naming ``source`` when the count disagrees."""
    if arr.ndim == 2 and arr.shape[1] == num_vertices * 3:
        return arr.reshape(arr.shape[0], num_vertices, 3)
    if arr.ndim == 3 and arr.shape[1:] == (num_vertices, 3):
        return arr
    raise DataError(
        f"{source}: vertex array of shape {tuple(arr.shape)} does not match the template's {num_vertices} "
        f"vertices (expected (T, {num_vertices * 3}) or (T, {num_vertices}, 3))"
    )


def frames_of_shape(shape: tuple[int, ...], num_vertices: int, source: str) -> int:
    if len(shape) == 2 and shape[1] == num_vertices * 3:
        return shape[0]
    if len(shape) == 3 and shape[1:] == (num_vertices, 3):
        return shape[0]
    raise DataError(
        f"{source}: vertex array of shape {shape} does not match the template's {num_vertices} vertices "
        f"(expected (T, {num_vertices * 3}) or (T, {num_vertices}, 3))"
    )


def check_finite(verts: np.ndarray, source: str) -> None:
    """DataError naming the file and the first bad frame when ``verts`` (T, V, 3) has NaN/inf."""
    bad = ~np.isfinite(verts).reshape(verts.shape[0], -1).all(axis=1)
    if bad.any():
        frames = np.flatnonzero(bad)
        raise DataError(f"{source}: {frames.size} frame(s) contain NaN or infinite values (first: frame {frames[0]})")


def check_duration(num_frames: int, fps: float, seconds: float, source: str) -> None:
    """DataError ("fps mismatch") when the audio and the frames at ``fps`` disagree grossly in length."""
    if num_frames < 1:
        raise DataError(f"{source}: the sequence has no frames")
    if seconds <= 0:
        raise DataError(f"{source}: the audio has zero length")
    motion = num_frames / fps
    ratio = seconds / motion
    lo, hi = DURATION_RATIO_RANGE
    if not lo <= ratio <= hi:
        raise DataError(
            f"{source}: fps mismatch: {num_frames} frames at {fps:g} fps last {motion:.2f} s but the audio lasts "
            f"{seconds:.2f} s (is the fps right?)"
        )


def subsample_step(stored_fps: float, fps: float, dataset: str) -> int:
    step = stored_fps / fps
    if fps <= 0 or abs(step - round(step)) > 1e-9 or round(step) < 1:
        raise DataError(f"{dataset}: fps {fps:g} is not the stored {stored_fps:g} fps divided by an integer")
    return int(round(step))


class SequenceDataset:
    """Base class: a lazy, indexed list of :class:`Sequence` records.

    Subclasses fill ``self._infos`` (one :class:`SequenceInfo` per usable sequence) and implement
    ``_load_vertices``, ``_load_audio`` and ``_load_neutral``.
    """

    #: short format name (``vocaset``, ``biwi6`` ...)
    format: str = ""

    def __init__(self, root: str | Path, *, name: str, fps: float, check: Check = "quick", strict: bool = False):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"{self.root}: no such dataset folder")
        if check not in ("quick", "full"):
            raise DataError(f"{self.root}: check must be 'quick' or 'full', got {check!r}")
        self.name = name
        self.fps = float(fps)
        self.strict = strict
        self.check = check
        self.skipped: list[tuple[str, str]] = []
        #: sequences left out by the published protocol itself (not errors), e.g. BIWI's emotional takes
        self.excluded: list[tuple[str, str]] = []
        self._infos: list[SequenceInfo] = []
        self._neutral_cache: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}

    # ----------------------------------------------------------------------------------------- indexing
    def _skip(self, name: str, reason: str) -> None:
        if self.strict:
            raise DataError(reason)
        log.warning("%s: skipping %s: %s", self.name, name, reason)
        self.skipped.append((name, reason))

    def _finish_index(self) -> None:
        """Sort, apply the full check if asked, and refuse an empty dataset."""
        self._infos.sort(key=lambda i: i.name)
        if self.check == "full":
            self.validate()
        if not self._infos:
            detail = "; ".join(f"{n}: {r}" for n, r in self.skipped[:5])
            raise DataError(
                f"{self.root}: no usable {self.format or 'dataset'} sequences found"
                + (f" ({len(self.skipped)} skipped: {detail})" if self.skipped else "")
            )

    def validate(self) -> list[tuple[str, str]]:
        """Read every frame and decode every clip; drop the sequences that fail into ``skipped``.

        Returns the newly skipped ``(name, reason)`` pairs.
        """
        keep: list[SequenceInfo] = []
        new: list[tuple[str, str]] = []
        for info in self._infos:
            try:
                self._load(info)
            except ScanTalkError as exc:
                if self.strict:
                    raise
                log.warning("%s: skipping %s: %s", self.name, info.name, exc)
                new.append((info.name, str(exc)))
                continue
            keep.append(info)
        self._infos = keep
        self.skipped.extend(new)
        return new

    # ----------------------------------------------------------------------------------- subclass API
    def _load_vertices(self, info: SequenceInfo) -> np.ndarray:  # (T, V, 3) at self.fps
        raise NotImplementedError

    def _load_audio(self, info: SequenceInfo) -> np.ndarray:  # (N,) f32 16 kHz
        raise NotImplementedError

    def _load_neutral(self, topology: str) -> tuple[np.ndarray, np.ndarray | None]:
        raise NotImplementedError

    # ----------------------------------------------------------------------------------- public API
    def neutral(self, topology: str) -> tuple[np.ndarray, np.ndarray | None]:
        """(template (V, 3) float64 metres, faces (F, 3) int64 | None) of a topology key (cached)."""
        if topology not in self._neutral_cache:
            self._neutral_cache[topology] = self._load_neutral(topology)
        return self._neutral_cache[topology]

    def neutrals(self) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
        """Every topology key used by this dataset -> (template float64, faces), without loading sequences."""
        return {key: self.neutral(key) for key in dict.fromkeys(i.topology for i in self._infos)}

    @property
    def infos(self) -> list[SequenceInfo]:
        """The index entries, in dataset order."""
        return list(self._infos)

    @property
    def names(self) -> list[str]:
        """Sequence names, in dataset order."""
        return [i.name for i in self._infos]

    @property
    def subjects(self) -> list[str]:
        """Distinct subjects, in first-seen order."""
        return list(dict.fromkeys(i.subject for i in self._infos))

    def __len__(self) -> int:
        return len(self._infos)

    def index_of(self, name: str) -> int:
        for k, info in enumerate(self._infos):
            if info.name == name:
                return k
        raise KeyError(f"{self.name}: no sequence named {name!r}")

    def __getitem__(self, key: int | str) -> Sequence:
        """Load one sequence (by position or name). Raises DataError naming the file on bad data."""
        if isinstance(key, str):
            key = self.index_of(key)
        return self._load(self._infos[key])

    def __iter__(self) -> Iterator[Sequence]:
        for info in self._infos:
            yield self._load(info)

    def try_get(self, key: int | str) -> Sequence | None:
        """Like ``self[key]`` but a sequence with bad data is recorded in ``skipped`` and ``None`` returned."""
        try:
            return self[key]
        except ScanTalkError as exc:
            name = key if isinstance(key, str) else self._infos[key].name
            log.warning("%s: skipping %s: %s", self.name, name, exc)
            if (name, str(exc)) not in self.skipped:
                self.skipped.append((name, str(exc)))
            return None

    def subset(self, names: list[str] | set[str]) -> "SequenceDataset":
        """A view on the sequences named in ``names`` (dataset order kept; unknown names ignored)."""
        wanted = set(names)
        sub = copy.copy(self)
        sub._infos = [i for i in self._infos if i.name in wanted]
        sub.skipped = list(self.skipped)
        return sub

    def _load(self, info: SequenceInfo) -> Sequence:
        template, faces = self.neutral(info.topology)
        verts = self._load_vertices(info)
        source = str(info.sources.get("vertices", info.name))
        if verts.shape[1] != template.shape[0]:
            raise DataError(
                f"{source}: {verts.shape[1]} vertices per frame but the neutral mesh has {template.shape[0]}"
            )
        verts = np.ascontiguousarray(verts, dtype=np.float32)
        check_finite(verts, source)
        try:
            audio = self._load_audio(info)
        except AudioError as exc:
            raise DataError(f"{info.name}: {exc}") from exc
        return Sequence(
            name=info.name,
            dataset=self.name,
            subject=info.subject,
            topology=info.topology,
            fps=self.fps if info.fps <= 0 else info.fps,
            audio=audio,
            template=template.astype(np.float32),
            faces=faces,
            vertices=verts,
            sentence=info.sentence,
            meta=dict(info.sources),
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(root={str(self.root)!r}, sequences={len(self)}, subjects={len(self.subjects)}, "
            f"fps={self.fps:g}, skipped={len(self.skipped)})"
        )
