"""VOCAset, in both published layouts: the official distribution (``data_verts.npy`` memory-mapped, legacy
pickles) and the FaceFormer / CodeTalker / ScanTalk folders (``vertices_npy/``, ``wav/``). Both take their
neutral meshes from ``templates.pkl`` and the faces from a FLAME mesh file (:class:`VocasetTemplates`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from scantalk.data.audio import load_audio_array
from scantalk.data.datasets.base import (
    Check,
    SequenceDataset,
    SequenceInfo,
    as_tv3,
    check_duration,
    read_neutral_mesh,
    subsample_step,
)
from scantalk.data.datasets.folder import FolderDataset
from scantalk.errors import DataError
from scantalk.safe_pickle import load_pickle

#: vertices of the FLAME topology VOCAset is registered to
FLAME_VERTICES = 5023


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
    verts, faces = read_neutral_mesh(path)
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


class VocasetTemplates:
    """VOCAset's neutral meshes: ``templates.pkl`` (subject -> (5023, 3)) with the faces of a FLAME mesh file.

    Args:
        root: the dataset folder.
        faces_mesh: the FLAME mesh file (``FLAME_sample.ply``); searched in and beside ``root`` when None.
    """

    def __init__(self, root: Path, faces_mesh: str | Path | None) -> None:
        self.path = Path(root) / "templates.pkl"
        if not self.path.is_file():
            raise DataError(f"{self.path}: missing (VOCAset templates: subject -> (5023, 3))")
        self.templates = _load_templates_pkl(self.path, FLAME_VERTICES)
        self.faces, self.faces_mesh = _find_flame_faces(Path(root), faces_mesh)

    def has(self, subject: str) -> bool:
        return subject in self.templates

    def source(self, subject: str) -> str:
        return str(self.path)

    def load(self, subject: str) -> tuple[np.ndarray, np.ndarray | None]:
        return self.templates[subject], self.faces


class VocasetOfficial(SequenceDataset):
    """VOCAset as officially distributed (``data_verts.npy`` memory-mapped, legacy pickles).

    Args:
        root: folder with ``data_verts.npy``, ``raw_audio_fixed.pkl``, ``templates.pkl``, ``subj_seq_to_idx.pkl``.
        faces_mesh: FLAME mesh file giving the faces (``FLAME_sample.ply``); searched in ``root`` when None.
        fps: frame rate to use: 30 (every 2nd stored 60 fps frame, as ScanTalk / FaceFormer) or 60.
        check: ``"quick"`` (headers) or ``"full"`` (read every frame and clip at construction).
        strict: raise on the first bad sequence instead of skipping it.
    """

    format = "vocaset"
    num_vertices = FLAME_VERTICES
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
        super().__init__(root, name=name, fps=fps, check=check, strict=strict)
        for f in ("data_verts.npy", "raw_audio_fixed.pkl", "subj_seq_to_idx.pkl"):
            if not (self.root / f).is_file():
                raise DataError(f"{self.root / f}: missing (official VOCAset layout)")
        self.templates = VocasetTemplates(self.root, faces_mesh)
        self.faces_mesh = self.templates.faces_mesh
        self._step = subsample_step(self.stored_fps, self.fps, str(self.root))
        self._verts_path = self.root / "data_verts.npy"
        try:
            raw_verts = np.load(self._verts_path, mmap_mode="r", allow_pickle=False)
        except Exception as exc:
            raise DataError(f"{self._verts_path}: not a readable .npy array ({exc})") from exc
        self._verts: np.ndarray | None = as_tv3(raw_verts, self.num_vertices, str(self._verts_path))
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
                if not self.templates.has(subj):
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
                    check_duration(rows.size, self.fps, audio_meta[(subj, sent)], src)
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

    def _load_neutral(self, topology: str) -> tuple[np.ndarray, np.ndarray | None]:
        return self.templates.load(topology.split("/", 1)[1])

    def _vertex_array(self) -> np.ndarray:
        if self._verts is None:
            self._verts = as_tv3(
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


class VocasetFaceFormer(FolderDataset):
    """VOCAset in the FaceFormer / CodeTalker / ScanTalk layout.

    ``vertices_npy/<subject>_<sentence>.npy`` (T, 15069) at 60 fps (every 2nd frame is used for 30 fps),
    ``wav/<subject>_<sentence>.wav``, ``templates.pkl`` (subject -> (5023, 3)); faces from ``faces_mesh``.
    """

    vertex_dir = "vertices_npy"
    format = "vocaset"
    num_vertices = FLAME_VERTICES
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
        self.neutral_source = self.templates = VocasetTemplates(self.root, faces_mesh)
        self.faces_mesh = self.templates.faces_mesh
        self._step = subsample_step(self.stored_fps, self.fps, str(self.root))
        self._index_folder(sorted(p.stem for p in vdir.glob("*.npy")))

    def _parse(self, stem: str) -> tuple[str, str]:
        return _parse_vocaset_name(stem)
