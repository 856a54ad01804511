"""What the folder layouts share: ``<vertex_dir>/<stem>.npy`` + ``wav/<stem>.wav`` per sequence, with the
neutral meshes from a :class:`NeutralSource` (composition: VOCAset's ``templates.pkl``, or a
``templates/<subject>.<ext>`` folder for BIWI_6 and Multiface).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Protocol

import numpy as np

from scantalk.data.audio import audio_duration, load_audio
from scantalk.data.datasets.base import (
    Check,
    SequenceDataset,
    SequenceInfo,
    as_tv3,
    check_duration,
    frames_of_shape,
    npy_shape,
    read_neutral_mesh,
    subsample_step,
)
from scantalk.errors import AudioError, DataError

log = logging.getLogger("scantalk.data.datasets")


class NeutralSource(Protocol):
    """Where a layout's neutral meshes come from, per subject."""

    def has(self, subject: str) -> bool:
        """True when ``subject`` has a neutral mesh."""

    def source(self, subject: str) -> str:
        """The file named in messages about ``subject``'s neutral mesh."""

    def load(self, subject: str) -> tuple[np.ndarray, np.ndarray | None]:
        """(template (V, 3) float64 metres, faces (F, 3) int64 | None)."""


class TemplateFolder:
    """Neutral meshes in ``root/templates/<subject><ext>`` (BIWI_6 ``.obj``, Multiface ``.ply``).

    Args:
        root: the dataset folder.
        ext: the template files' extension (with the dot).
        expected_vertices: the published topology's vertex count (a warning when a file differs; 0: no check).
        layout: the layout's name, for messages.
    """

    def __init__(self, root: Path, ext: str, expected_vertices: int, layout: str) -> None:
        self.root = Path(root)
        self.ext = ext
        self.expected_vertices = expected_vertices
        self.layout = layout

    def path(self, subject: str) -> Path:
        return self.root / "templates" / f"{subject}{self.ext}"

    def has(self, subject: str) -> bool:
        return self.path(subject).is_file()

    def source(self, subject: str) -> str:
        return str(self.path(subject))

    def load(self, subject: str) -> tuple[np.ndarray, np.ndarray | None]:
        path = self.path(subject)
        verts, faces = read_neutral_mesh(path)
        if self.expected_vertices and verts.shape[0] != self.expected_vertices:
            log.warning("%s: %d vertices, the published %s topology has %d", path, verts.shape[0], self.layout,
                        self.expected_vertices)
        return verts, faces


class FolderDataset(SequenceDataset):
    """Sequences stored as ``<vertex_dir>/<stem>.npy`` (T, V*3) or (T, V, 3) at ``stored_fps`` and
    ``<wav_dir>/<stem>.wav``; subclasses set :attr:`neutrals`, then call :meth:`_index_folder`.

    Args:
        root, name, fps, check, strict: see :class:`SequenceDataset` (``fps`` must divide ``stored_fps``).
        required: sub-folders that must exist (their absence names the layout).
    """

    vertex_dir = "vertices"
    wav_dir = "wav"
    stored_fps = 30.0
    neutral_source: NeutralSource

    def __init__(self, root: str | Path, *, name: str, fps: float, check: Check, strict: bool,
                 required: tuple[str, ...] = ()) -> None:
        super().__init__(root, name=name, fps=fps, check=check, strict=strict)
        for sub in required:
            if not (self.root / sub).is_dir():
                raise DataError(f"{self.root / sub}: missing ({self.format} layout: {', '.join(f'{r}/' for r in required)})")
        self._step = subsample_step(self.stored_fps, self.fps, str(self.root))

    def _parse(self, stem: str) -> tuple[str, str]:
        """``<subject>_<sentence>`` -> (subject, sentence); the layouts differ in which underscore splits."""
        raise NotImplementedError

    def _index_folder(self, stems: list[str]) -> None:
        vdir, wdir = self.root / self.vertex_dir, self.root / self.wav_dir
        for stem in stems:
            try:
                subject, sentence = self._parse(stem)
            except DataError as exc:
                self._skip(stem, str(exc))
                continue
            vpath, wpath = vdir / f"{stem}.npy", wdir / f"{stem}.wav"
            try:
                if not self.neutral_source.has(subject):
                    raise DataError(f"{self.neutral_source.source(subject)}: no neutral mesh for subject {subject}")
                if not vpath.is_file():
                    raise DataError(f"{vpath}: missing vertex file for {stem}")
                if not wpath.is_file():
                    raise DataError(f"{wpath}: missing audio for {stem}")
                num_vertices = self.neutral(f"{self.name}/{subject}")[0].shape[0]
                stored = frames_of_shape(npy_shape(vpath), num_vertices, str(vpath))
                frames = len(range(0, stored, self._step))
                try:
                    seconds = audio_duration(wpath)
                except AudioError as exc:
                    raise DataError(str(exc)) from exc
                check_duration(frames, self.fps, seconds, str(vpath))
            except DataError as exc:
                self._skip(stem, str(exc))
                continue
            self._infos.append(
                SequenceInfo(
                    stem, subject, sentence, f"{self.name}/{subject}", self.fps, frames, num_vertices,
                    {"vertices": str(vpath), "audio": str(wpath)},
                )
            )
        self._finish_index()

    def _load_neutral(self, topology: str) -> tuple[np.ndarray, np.ndarray | None]:
        return self.neutral_source.load(topology.split("/", 1)[1])

    def _load_vertices(self, info: SequenceInfo) -> np.ndarray:
        path = Path(info.sources["vertices"])
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except Exception as exc:
            raise DataError(f"{path}: not a readable .npy array ({exc})") from exc
        return np.asarray(as_tv3(arr, info.num_vertices, str(path))[:: self._step], dtype=np.float32)

    def _load_audio(self, info: SequenceInfo) -> np.ndarray:
        return load_audio(info.sources["audio"])


def split_first_underscore(stem: str, what: str) -> tuple[str, str]:
    """``F1_01`` -> (``F1``, ``01``): BIWI_6 and Multiface names (``what`` names the first part)."""
    if "_" not in stem:
        raise DataError(f"{stem}: cannot split the name into <{what}>_<sequence>")
    subject, sentence = stem.split("_", 1)
    return subject, sentence
