"""Training / evaluation sequences read lazily from the published dataset layouts.

Every dataset yields :class:`Sequence` records (audio 16 kHz mono float32, neutral mesh, ground-truth
vertices (T, V, 3) float32 in metres at the dataset's fps, subject, dataset name, topology key). The
layouts are read exactly as published (``docs/reference.md``, "Data"):

=====================  ==========================================================================================
:class:`VocasetOfficial`  ``data_verts.npy`` (N, 5023, 3) memory-mapped, 60 fps; ``raw_audio_fixed.pkl``
                          ``[subject][sentence] -> {'audio', 'sample_rate'}``; ``templates.pkl`` subject ->
                          (5023, 3); ``subj_seq_to_idx.pkl`` ``[subject][sentence][frame] -> row``; faces from
                          a FLAME mesh file (``FLAME_sample.ply``). Every 2nd frame is used (30 fps).
:class:`VocasetFaceFormer` ``vertices_npy/<subject>_<sentence>.npy`` (T, 15069) 60 fps -> every 2nd frame;
                          ``wav/<same>.wav``; ``templates.pkl``; faces from a FLAME mesh file.
:class:`Biwi6`            ``vertices/<subj>_<seq>.npy``, ``wav/<subj>_<seq>.wav``, ``templates/<subj>.obj``;
                          25 fps; wav files whose 4th character is ``e`` (emotional takes) are skipped.
:class:`Multiface`        ``vertices/<date>_<seq>.npy``, ``wav/``, ``templates/<date>.ply``; 30 fps.
:class:`GenericDataset`   the scantalk generic layout (``docs/interfaces.md``): ``dataset.json``,
                          ``meshes/``, ``sequences/<seq>/meta.json`` + ``vertices.npy`` + audio.
=====================  ==========================================================================================

Datasets are lazy: construction indexes the files and checks what is cheap to check (files present, array
shapes from the ``.npy`` headers, vertex counts against the template, audio headers, audio duration against
``frames / fps``); a sequence that fails is left out and reported in ``dataset.skipped`` as ``(name, reason)``
(``strict=True`` raises :class:`~scantalk.errors.DataError` instead). ``check="full"`` (or
:meth:`SequenceDataset.validate`) also reads every frame and decodes every audio clip, so that nothing can
fail later mid-epoch (NaN frames, corrupt audio). Without it, :meth:`SequenceDataset.__getitem__` raises
``DataError`` naming the file for such a sequence and :meth:`SequenceDataset.try_get` records a skip and
returns ``None``.

``Sequence.topology`` is a key of the NEUTRAL MESH (``"<dataset>/<subject>"`` for the published datasets,
``"<name>/<neutral file>"`` for the generic layout): sequences that share it share their surface operators.
:meth:`SequenceDataset.neutrals` returns each key's (template, faces) without loading any sequence.
"""

from __future__ import annotations

import copy
import json
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from scantalk.data.audio import TARGET_SAMPLE_RATE, audio_duration, load_audio, load_audio_array
from scantalk.safe_pickle import load_pickle
from scantalk.errors import AudioError, DataError, MeshError, ScanTalkError

__all__ = [
    "Sequence",
    "SequenceInfo",
    "SequenceDataset",
    "VocasetOfficial",
    "VocasetFaceFormer",
    "Biwi6",
    "Multiface",
    "GenericDataset",
    "MixedPool",
    "open_dataset",
    "detect_format",
    "DATASET_FORMATS",
]

log = logging.getLogger(__name__)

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
        return float(self.audio.shape[0]) / TARGET_SAMPLE_RATE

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


def _read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(vertices (V,3) f64, faces (F,3) i64 | None) of a mesh file; DataError naming it when unreadable."""
    from scantalk.geometry.io import read_mesh

    try:
        mesh = read_mesh(path)
    except (MeshError, OSError) as exc:
        raise DataError(f"{path}: cannot read the neutral mesh: {exc}") from exc
    faces = None if mesh.is_point_cloud else mesh.faces
    return mesh.vertices, faces


def _npy_shape(path: Path) -> tuple[int, ...]:
    """Shape of a .npy file from its header (no data read)."""
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except Exception as exc:
        raise DataError(f"{path}: not a readable .npy array ({exc})") from exc
    return tuple(int(s) for s in arr.shape)


def _as_tv3(arr: np.ndarray, num_vertices: int, source: str) -> np.ndarray:
    """(T, V*3) or (T, V, 3) -> (T, V, 3) view; DataError naming ``source`` when the count disagrees."""
    if arr.ndim == 2 and arr.shape[1] == num_vertices * 3:
        return arr.reshape(arr.shape[0], num_vertices, 3)
    if arr.ndim == 3 and arr.shape[1:] == (num_vertices, 3):
        return arr
    raise DataError(
        f"{source}: vertex array of shape {tuple(arr.shape)} does not match the template's {num_vertices} "
        f"vertices (expected (T, {num_vertices * 3}) or (T, {num_vertices}, 3))"
    )


def _frames_of_shape(shape: tuple[int, ...], num_vertices: int, source: str) -> int:
    if len(shape) == 2 and shape[1] == num_vertices * 3:
        return shape[0]
    if len(shape) == 3 and shape[1:] == (num_vertices, 3):
        return shape[0]
    raise DataError(
        f"{source}: vertex array of shape {shape} does not match the template's {num_vertices} vertices "
        f"(expected (T, {num_vertices * 3}) or (T, {num_vertices}, 3))"
    )


def _check_finite(verts: np.ndarray, source: str) -> None:
    """DataError naming the file and the first bad frame when ``verts`` (T, V, 3) has NaN/inf."""
    bad = ~np.isfinite(verts).reshape(verts.shape[0], -1).all(axis=1)
    if bad.any():
        frames = np.flatnonzero(bad)
        raise DataError(f"{source}: {frames.size} frame(s) contain NaN or infinite values (first: frame {frames[0]})")


def _check_duration(num_frames: int, fps: float, seconds: float, source: str) -> None:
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


def _subsample_step(stored_fps: float, fps: float, dataset: str) -> int:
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
        _check_finite(verts, source)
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


# ============================================================================================ VOCAset
def _find_flame_faces(root: Path, faces_mesh: str | Path | None) -> tuple[np.ndarray, Path]:
    if faces_mesh is None:
        for cand in (root / "FLAME_sample.ply", root / "templates" / "FLAME_sample.ply", root.parent / "FLAME_sample.ply"):
            if cand.is_file():
                faces_mesh = cand
                break
        else:
            raise DataError(
                f"{root}: VOCAset stores no faces: pass the FLAME mesh file (FLAME_sample.ply, 5023 vertices) "
                "as faces_mesh= / --faces-mesh"
            )
    path = Path(faces_mesh)
    if not path.is_file():
        raise DataError(f"{path}: no such FLAME mesh file")
    verts, faces = _read_mesh(path)
    if faces is None:
        raise DataError(f"{path}: the FLAME mesh has no faces")
    if verts.shape[0] != 5023:
        raise DataError(f"{path}: a FLAME mesh has 5023 vertices, this file has {verts.shape[0]}")
    return faces, path


def _load_templates_pkl(path: Path, num_vertices: int) -> dict[str, np.ndarray]:
    raw = load_pickle(path)
    if not isinstance(raw, dict):
        raise DataError(f"{path}: expected a dict subject -> (V, 3) array, got {type(raw).__name__}")
    out: dict[str, np.ndarray] = {}
    for subj, arr in raw.items():
        a = np.asarray(arr, dtype=np.float64)
        if a.ndim == 1 and a.size == num_vertices * 3:
            a = a.reshape(num_vertices, 3)
        if a.shape != (num_vertices, 3):
            raise DataError(f"{path}: template of {subj!r} has shape {a.shape}, expected ({num_vertices}, 3)")
        if not np.isfinite(a).all():
            raise DataError(f"{path}: template of {subj!r} contains NaN or infinite values")
        out[str(subj)] = a
    return out


class _VocasetBase(SequenceDataset):
    format = "vocaset"
    num_vertices = 5023
    stored_fps = 60.0

    def _setup_templates(self, faces_mesh: str | Path | None) -> None:
        tpath = self.root / "templates.pkl"
        if not tpath.is_file():
            raise DataError(f"{tpath}: missing (VOCAset templates: subject -> (5023, 3))")
        self._templates = _load_templates_pkl(tpath, self.num_vertices)
        self._faces, self.faces_mesh = _find_flame_faces(self.root, faces_mesh)
        self._step = _subsample_step(self.stored_fps, self.fps, str(self.root))

    def _load_neutral(self, topology: str) -> tuple[np.ndarray, np.ndarray | None]:
        subject = topology.split("/", 1)[1]
        return self._templates[subject], self._faces


class VocasetOfficial(_VocasetBase):
    """VOCAset as officially distributed (``data_verts.npy`` memory-mapped, legacy pickles).

    Args:
        root: folder with ``data_verts.npy``, ``raw_audio_fixed.pkl``, ``templates.pkl``, ``subj_seq_to_idx.pkl``.
        faces_mesh: FLAME mesh file giving the faces (``FLAME_sample.ply``); searched in ``root`` when None.
        fps: frame rate to use: 30 (every 2nd stored 60 fps frame, as ScanTalk / FaceFormer) or 60.
        check: ``"quick"`` (headers) or ``"full"`` (read every frame and clip at construction).
        strict: raise on the first bad sequence instead of skipping it.
    """

    def __init__(
        self,
        root: str | Path,
        *,
        faces_mesh: str | Path | None = None,
        fps: float = 30.0,
        check: Check = "quick",
        strict: bool = False,
        name: str = "vocaset",
    ):
        super().__init__(root, name=name, fps=fps, check=check, strict=strict)
        for f in ("data_verts.npy", "raw_audio_fixed.pkl", "subj_seq_to_idx.pkl"):
            if not (self.root / f).is_file():
                raise DataError(f"{self.root / f}: missing (official VOCAset layout)")
        self._setup_templates(faces_mesh)
        self._verts_path = self.root / "data_verts.npy"
        try:
            raw_verts = np.load(self._verts_path, mmap_mode="r", allow_pickle=False)
        except Exception as exc:
            raise DataError(f"{self._verts_path}: not a readable .npy array ({exc})") from exc
        self._verts: np.ndarray | None = _as_tv3(raw_verts, self.num_vertices, str(self._verts_path))
        self._audio_pkl: dict | None = None
        index = load_pickle(self.root / "subj_seq_to_idx.pkl")
        if not isinstance(index, dict):
            raise DataError(f"{self.root / 'subj_seq_to_idx.pkl'}: expected [subject][sentence][frame] -> row")
        self._rows: dict[str, np.ndarray] = {}
        n_rows = raw_verts.shape[0]
        audio_meta = self._audio_index()
        for subj, sentences in index.items():
            subj = str(subj)
            if not isinstance(sentences, dict):
                self._skip(subj, f"{self.root / 'subj_seq_to_idx.pkl'}: entry of {subj} is not a sentence dict")
                continue
            for sent, frames in sentences.items():
                sent = str(sent)
                name = f"{subj}_{sent}"
                src = f"{self._verts_path} [{subj}][{sent}]"
                if subj not in self._templates:
                    self._skip(name, f"{self.root / 'templates.pkl'}: no template for subject {subj}")
                    continue
                try:
                    if not isinstance(frames, dict):
                        raise DataError(f"{src}: expected a frame -> row dict")
                    rows = np.asarray([frames[k] for k in sorted(frames)], dtype=np.int64)[:: self._step]
                    if rows.size == 0:
                        raise DataError(f"{src}: the sequence has no frames")
                    if rows.min() < 0 or rows.max() >= n_rows:
                        raise DataError(f"{src}: frame rows outside data_verts.npy (0..{n_rows - 1})")
                    if (subj, sent) not in audio_meta:
                        raise DataError(f"{self.root / 'raw_audio_fixed.pkl'}: no audio for [{subj}][{sent}]")
                    _check_duration(rows.size, self.fps, audio_meta[(subj, sent)], src)
                except DataError as exc:
                    self._skip(name, str(exc))
                    continue
                self._rows[name] = rows
                self._infos.append(
                    SequenceInfo(
                        name, subj, sent, f"{self.name}/{subj}", self.fps, int(rows.size), self.num_vertices,
                        {"vertices": str(self._verts_path), "audio": str(self.root / "raw_audio_fixed.pkl")},
                    )
                )
        self._finish_index()

    def __getstate__(self) -> dict[str, Any]:
        # DataLoader workers started with spawn pickle the dataset: never ship the memory map (it would be
        # read whole) or the decoded audio pickle; each worker reopens them on first use.
        state = self.__dict__.copy()
        state["_verts"] = None
        state["_audio_pkl"] = None
        return state

    def _vertex_array(self) -> np.ndarray:
        if self._verts is None:
            self._verts = _as_tv3(
                np.load(self._verts_path, mmap_mode="r", allow_pickle=False), self.num_vertices, str(self._verts_path)
            )
        return self._verts

    def _audio_dict(self) -> dict:
        if self._audio_pkl is None:
            raw = load_pickle(self.root / "raw_audio_fixed.pkl")
            if not isinstance(raw, dict):
                raise DataError(f"{self.root / 'raw_audio_fixed.pkl'}: expected [subject][sentence] -> {{audio, sample_rate}}")
            self._audio_pkl = raw
        return self._audio_pkl

    def _audio_index(self) -> dict[tuple[str, str], float]:
        """(subject, sentence) -> duration in seconds, for every clip in raw_audio_fixed.pkl."""
        out = {}
        for subj, sents in self._audio_dict().items():
            for sent, rec in dict(sents).items():
                try:
                    out[(str(subj), str(sent))] = len(rec["audio"]) / float(rec["sample_rate"])
                except (KeyError, TypeError, ZeroDivisionError):
                    out[(str(subj), str(sent))] = 0.0
        return out

    def _load_vertices(self, info: SequenceInfo) -> np.ndarray:
        return np.asarray(self._vertex_array()[self._rows[info.name]], dtype=np.float32)

    def _load_audio(self, info: SequenceInfo) -> np.ndarray:
        src = f"{self.root / 'raw_audio_fixed.pkl'} [{info.subject}][{info.sentence}]"
        try:
            rec = self._audio_dict()[info.subject][info.sentence]
            samples, rate = np.asarray(rec["audio"]), float(rec["sample_rate"])
        except (KeyError, TypeError) as exc:
            raise DataError(f"{src}: missing or malformed audio record ({exc})") from exc
        return load_audio_array(samples, rate, name=src)


def _parse_vocaset_name(stem: str) -> tuple[str, str]:
    """``FaceTalk_170725_00137_TA_sentence01`` -> (``FaceTalk_170725_00137_TA``, ``sentence01``)."""
    if "_" not in stem:
        raise DataError(f"{stem}: cannot split the name into <subject>_<sentence>")
    subject, sentence = stem.rsplit("_", 1)
    return subject, sentence


class _FolderDataset(SequenceDataset):
    """Shared code of the ``vertices*/<subj>_<seq>.npy`` + ``wav/<same>.wav`` layouts."""

    num_vertices: int = 0
    vertex_dir = "vertices"
    wav_dir = "wav"
    stored_fps = 30.0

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
                if not self._has_subject(subject):
                    raise DataError(f"{self._template_source(subject)}: no neutral mesh for subject {subject}")
                if not vpath.is_file():
                    raise DataError(f"{vpath}: missing vertex file for {stem}")
                if not wpath.is_file():
                    raise DataError(f"{wpath}: missing audio for {stem}")
                stored = _frames_of_shape(_npy_shape(vpath), self._num_vertices_of(subject), str(vpath))
                frames = len(range(0, stored, self._step))
                try:
                    seconds = audio_duration(wpath)
                except AudioError as exc:
                    raise DataError(str(exc)) from exc
                _check_duration(frames, self.fps, seconds, str(vpath))
            except DataError as exc:
                self._skip(stem, str(exc))
                continue
            self._infos.append(
                SequenceInfo(
                    stem, subject, sentence, f"{self.name}/{subject}", self.fps, frames,
                    self._num_vertices_of(subject), {"vertices": str(vpath), "audio": str(wpath)},
                )
            )
        self._finish_index()

    def _parse(self, stem: str) -> tuple[str, str]:
        return _parse_vocaset_name(stem)

    def _has_subject(self, subject: str) -> bool:
        raise NotImplementedError

    def _template_source(self, subject: str) -> str:
        raise NotImplementedError

    def _num_vertices_of(self, subject: str) -> int:
        return self.neutral(f"{self.name}/{subject}")[0].shape[0]

    def _load_vertices(self, info: SequenceInfo) -> np.ndarray:
        path = Path(info.sources["vertices"])
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except Exception as exc:
            raise DataError(f"{path}: not a readable .npy array ({exc})") from exc
        return np.asarray(_as_tv3(arr, info.num_vertices, str(path))[:: self._step], dtype=np.float32)

    def _load_audio(self, info: SequenceInfo) -> np.ndarray:
        return load_audio(info.sources["audio"])


class VocasetFaceFormer(_FolderDataset, _VocasetBase):
    """VOCAset in the FaceFormer / CodeTalker / ScanTalk layout.

    ``vertices_npy/<subject>_<sentence>.npy`` (T, 15069) at 60 fps (every 2nd frame is used for 30 fps),
    ``wav/<subject>_<sentence>.wav``, ``templates.pkl`` (subject -> (5023, 3)); faces from ``faces_mesh``.
    """

    vertex_dir = "vertices_npy"
    format = "vocaset"
    num_vertices = 5023
    stored_fps = 60.0

    def __init__(
        self,
        root: str | Path,
        *,
        faces_mesh: str | Path | None = None,
        fps: float = 30.0,
        check: Check = "quick",
        strict: bool = False,
        name: str = "vocaset",
    ):
        SequenceDataset.__init__(self, root, name=name, fps=fps, check=check, strict=strict)
        vdir = self.root / self.vertex_dir
        if not vdir.is_dir():
            raise DataError(f"{vdir}: missing (VOCAset FaceFormer layout: vertices_npy/, wav/, templates.pkl)")
        self._setup_templates(faces_mesh)
        self._index_folder(sorted(p.stem for p in vdir.glob("*.npy")))

    def _has_subject(self, subject: str) -> bool:
        return subject in self._templates

    def _template_source(self, subject: str) -> str:
        return str(self.root / "templates.pkl")


class _TemplateFolderDataset(_FolderDataset):
    """``templates/<subject>.<ext>`` neutral meshes (BIWI_6, Multiface)."""

    template_ext = ".obj"
    expected_vertices: int = 0

    def _template_path(self, subject: str) -> Path:
        return self.root / "templates" / f"{subject}{self.template_ext}"

    def _has_subject(self, subject: str) -> bool:
        return self._template_path(subject).is_file()

    def _template_source(self, subject: str) -> str:
        return str(self._template_path(subject))

    def _load_neutral(self, topology: str) -> tuple[np.ndarray, np.ndarray | None]:
        subject = topology.split("/", 1)[1]
        path = self._template_path(subject)
        verts, faces = _read_mesh(path)
        if self.expected_vertices and verts.shape[0] != self.expected_vertices:
            log.warning("%s: %d vertices, the published %s topology has %d", path, verts.shape[0], self.format,
                        self.expected_vertices)
        return verts, faces

    def _start(self, root: str | Path, name: str, fps: float, check: Check, strict: bool) -> None:
        SequenceDataset.__init__(self, root, name=name, fps=fps, check=check, strict=strict)
        self._step = _subsample_step(self.stored_fps, self.fps, str(self.root))
        for sub in (self.vertex_dir, self.wav_dir, "templates"):
            if not (self.root / sub).is_dir():
                raise DataError(f"{self.root / sub}: missing ({self.format} layout: vertices/, wav/, templates/)")


class Biwi6(_TemplateFolderDataset):
    """ScanTalk's BIWI_6 layout: ``vertices/<subj>_<seq>.npy``, ``wav/<subj>_<seq>.wav``, ``templates/<subj>.obj``.

    25 fps, 3895 vertices (metres, VOCA frame). As the published loader does, wav files whose 4th character is
    ``e`` (``F1_e01.wav``: emotional takes) are left out (listed in ``excluded``) unless ``include_emotional``.
    """

    format = "biwi6"
    stored_fps = 25.0
    expected_vertices = 3895
    template_ext = ".obj"

    def __init__(
        self,
        root: str | Path,
        *,
        fps: float = 25.0,
        check: Check = "quick",
        strict: bool = False,
        include_emotional: bool = False,
        name: str = "biwi6",
    ):
        self._start(root, name, fps, check, strict)
        stems = []
        for wav in sorted((self.root / self.wav_dir).glob("*.wav")):
            if len(wav.name) > 3 and wav.name[3] == "e" and not include_emotional:
                self.excluded.append((wav.stem, "emotional take (4th character 'e'), left out as in ScanTalk"))
                continue
            stems.append(wav.stem)
        self._index_folder(stems)

    def _parse(self, stem: str) -> tuple[str, str]:
        if "_" not in stem:
            raise DataError(f"{stem}: cannot split the name into <subject>_<sequence>")
        subject, sentence = stem.split("_", 1)
        return subject, sentence


class Multiface(_TemplateFolderDataset):
    """ScanTalk's Multiface layout: ``vertices/<date>_<seq>.npy``, ``wav/``, ``templates/<date>.ply``; 30 fps, 5471 vertices."""

    format = "multiface"
    stored_fps = 30.0
    expected_vertices = 5471
    template_ext = ".ply"

    def __init__(
        self,
        root: str | Path,
        *,
        fps: float = 30.0,
        check: Check = "quick",
        strict: bool = False,
        name: str = "multiface",
    ):
        self._start(root, name, fps, check, strict)
        self._index_folder(sorted(p.stem for p in (self.root / self.vertex_dir).glob("*.npy")))

    def _parse(self, stem: str) -> tuple[str, str]:
        if "_" not in stem:
            raise DataError(f"{stem}: cannot split the name into <date>_<sequence>")
        subject, sentence = stem.split("_", 1)
        return subject, sentence


# ============================================================================================ generic
class GenericDataset(SequenceDataset):
    """The scantalk generic layout (``docs/interfaces.md``), written by ``scantalk synth`` or by hand.

    ``ROOT/dataset.json`` (``format: scantalk-generic``, ``version: 1``, ``name``, optional ``splits``);
    ``ROOT/meshes/<key>.ply|obj`` neutral meshes; ``ROOT/sequences/<seq>/meta.json`` with ``subject``,
    ``neutral`` (relative to ROOT), ``fps``, ``audio`` and ``vertices`` (relative to the sequence folder),
    optional ``topology`` and free extra keys (kept in ``Sequence.meta``). Every sequence has its own fps.
    """

    format = "generic"

    def __init__(self, root: str | Path, *, check: Check = "quick", strict: bool = False, name: str | None = None):
        root = Path(root)
        desc_path = root / "dataset.json"
        if not desc_path.is_file():
            raise DataError(f"{desc_path}: missing (scantalk generic layout)")
        try:
            desc = json.loads(desc_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DataError(f"{desc_path}: not valid JSON ({exc})") from exc
        if not isinstance(desc, dict) or desc.get("format") != "scantalk-generic":
            raise DataError(f"{desc_path}: 'format' must be 'scantalk-generic'")
        if int(desc.get("version", 1)) > 1:
            raise DataError(f"{desc_path}: version {desc.get('version')} is newer than this scantalk reads (1)")
        super().__init__(root, name=name or str(desc.get("name") or root.name), fps=0.0, check=check, strict=strict)
        self.description = desc
        self.splits: dict[str, list[str]] = {
            str(k): [str(s) for s in v] for k, v in dict(desc.get("splits") or {}).items()
        }
        self._neutral_paths: dict[str, Path] = {}
        seq_root = self.root / "sequences"
        if not seq_root.is_dir():
            raise DataError(f"{seq_root}: missing (scantalk generic layout)")
        for seq_dir in sorted(p for p in seq_root.iterdir() if p.is_dir()):
            self._index_sequence(seq_dir)
        fps_values = {i.fps for i in self._infos}
        self.fps = fps_values.pop() if len(fps_values) == 1 else 0.0
        self._finish_index()

    def _resolve(self, rel: str, first: Path, second: Path) -> Path:
        p = Path(rel)
        if p.is_absolute():
            return p
        return first / p if (first / p).exists() or not (second / p).exists() else second / p

    def _index_sequence(self, seq_dir: Path) -> None:
        name = seq_dir.name
        meta_path = seq_dir / "meta.json"
        try:
            if not meta_path.is_file():
                raise DataError(f"{meta_path}: missing")
            try:
                meta = json.loads(meta_path.read_text())
            except json.JSONDecodeError as exc:
                raise DataError(f"{meta_path}: not valid JSON ({exc})") from exc
            for key in ("neutral", "fps"):
                if key not in meta:
                    raise DataError(f"{meta_path}: missing key {key!r}")
            fps = float(meta["fps"])
            if not math.isfinite(fps) or fps <= 0:
                raise DataError(f"{meta_path}: invalid fps {meta['fps']!r}")
            neutral = self._resolve(str(meta["neutral"]), self.root, seq_dir)
            vpath = self._resolve(str(meta.get("vertices", "vertices.npy")), seq_dir, self.root)
            apath = self._resolve(str(meta.get("audio", "audio.wav")), seq_dir, self.root)
            if not neutral.is_file():
                raise DataError(f"{neutral}: missing neutral mesh named in {meta_path}")
            if not vpath.is_file():
                raise DataError(f"{vpath}: missing vertex file")
            if not apath.is_file():
                raise DataError(f"{apath}: missing audio for {name}")
            key = f"{self.name}/{neutral.relative_to(self.root).as_posix() if neutral.is_relative_to(self.root) else neutral}"
            self._neutral_paths[key] = neutral
            num_vertices = self.neutral(key)[0].shape[0]
            frames = _frames_of_shape(_npy_shape(vpath), num_vertices, str(vpath))
            try:
                seconds = audio_duration(apath)
            except AudioError as exc:
                raise DataError(str(exc)) from exc
            _check_duration(frames, fps, seconds, str(vpath))
        except DataError as exc:
            self._skip(name, str(exc))
            return
        extra = {k: v for k, v in meta.items() if k not in ("vertices", "audio")}
        extra.update({"vertices": str(vpath), "audio": str(apath), "neutral": str(neutral)})
        subject = str(meta.get("subject", name))
        self._infos.append(
            SequenceInfo(name, subject, str(meta.get("sentence", name)), key, fps, frames, num_vertices, extra)
        )

    def _load_neutral(self, topology: str) -> tuple[np.ndarray, np.ndarray | None]:
        return _read_mesh(self._neutral_paths[topology])

    def _load_vertices(self, info: SequenceInfo) -> np.ndarray:
        path = Path(info.sources["vertices"])
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except Exception as exc:
            raise DataError(f"{path}: not a readable .npy array ({exc})") from exc
        return np.asarray(_as_tv3(arr, info.num_vertices, str(path)), dtype=np.float32)

    def _load_audio(self, info: SequenceInfo) -> np.ndarray:
        return load_audio(info.sources["audio"])


# ============================================================================================ pool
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


# ============================================================================================ opening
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
