"""The scantalk generic layout (``docs/interfaces.md``): ``dataset.json``, ``meshes/``,
``sequences/<seq>/meta.json`` + ``vertices.npy`` + audio; every sequence has its own fps.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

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
)
from scantalk.errors import AudioError, DataError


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
            frames = frames_of_shape(npy_shape(vpath), num_vertices, str(vpath))
            try:
                seconds = audio_duration(apath)
            except AudioError as exc:
                raise DataError(str(exc)) from exc
            check_duration(frames, fps, seconds, str(vpath))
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
        return read_neutral_mesh(self._neutral_paths[topology])

    def _load_vertices(self, info: SequenceInfo) -> np.ndarray:
        path = Path(info.sources["vertices"])
        try:
            arr = np.load(path, mmap_mode="r", allow_pickle=False)
        except Exception as exc:
            raise DataError(f"{path}: not a readable .npy array ({exc})") from exc
        return np.asarray(as_tv3(arr, info.num_vertices, str(path)), dtype=np.float32)

    def _load_audio(self, info: SequenceInfo) -> np.ndarray:
        return load_audio(info.sources["audio"])
