"""The one animation record: what the pipeline returns, every exporter writes and the npz reader returns.

An :class:`Animation` is a mesh sequence in the user's frame: (T, V, 3) float32 vertices in the
input mesh's own units and vertex order, its faces, a frame rate, and optionally the speech that
drives it (a waveform and/or the path of the audio file) and the pipeline's report.

:meth:`Animation.checked` is the one validator (shapes, dtypes, finiteness, face indices, audio):
entry points (the pipeline, :func:`scantalk.export.write_animation`, each writer called directly)
build or check the record through it once; a record that passed it is not checked again.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scantalk.constants import SAMPLE_RATE
from scantalk.errors import ExportError, ScanTalkError


def _checked_vertices(vertices: Any, name: str, error: type[ScanTalkError]) -> np.ndarray:
    try:
        v = np.asarray(vertices)
    except Exception as exc:  # noqa: BLE001 - anything not array-like
        raise error(f"{name}: vertices are not an array ({exc})") from exc
    if v.ndim == 2 and v.shape[-1] == 3:
        raise error(f"{name}: vertices must have shape (T, V, 3), got {v.shape} "
                    "(a single frame? add a leading axis: vertices[None])")
    if v.ndim != 3 or v.shape[2] != 3:
        raise error(f"{name}: vertices must have shape (T, V, 3), got {v.shape}")
    if v.shape[0] == 0:
        raise error(f"{name}: the animation has no frames (T == 0)")
    if v.shape[1] == 0:
        raise error(f"{name}: the animation has no vertices (V == 0)")
    if not (np.issubdtype(v.dtype, np.floating) or np.issubdtype(v.dtype, np.integer)):
        raise error(f"{name}: vertices must be numeric, got dtype {v.dtype}")
    v = np.ascontiguousarray(v, dtype=np.float32)
    finite = np.isfinite(v).all(axis=(1, 2))
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise error(f"{name}: vertices contain NaN or inf in {bad.size} frame(s), "
                    f"first at frame {int(bad[0])}")
    return v


def _checked_faces(faces: Any, num_vertices: int, name: str, error: type[ScanTalkError]) -> np.ndarray | None:
    if faces is None:
        return None
    f = np.asarray(faces)
    if f.size == 0:
        return None
    if f.ndim != 2 or f.shape[1] != 3:
        raise error(f"{name}: faces must have shape (F, 3), got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        if not np.issubdtype(f.dtype, np.floating) or not np.all(np.mod(f, 1) == 0):
            raise error(f"{name}: face indices must be integers, got dtype {f.dtype}")
    f = np.ascontiguousarray(f, dtype=np.int64)
    lo, hi = int(f.min()), int(f.max())
    if lo < 0 or hi >= num_vertices:
        raise error(f"{name}: face indices out of range [0, {num_vertices}): min {lo}, max {hi}")
    return f


def _checked_fps(fps: Any, name: str, error: type[ScanTalkError]) -> float:
    try:
        fps_f = float(fps)
    except (TypeError, ValueError) as exc:
        raise error(f"{name}: fps must be a number, got {fps!r}") from exc
    if not np.isfinite(fps_f) or fps_f <= 0:
        raise error(f"{name}: fps must be finite and > 0, got {fps!r}")
    return fps_f


def _checked_audio(audio: Any, sample_rate: Any, name: str,
                   error: type[ScanTalkError]) -> tuple[np.ndarray | None, int]:
    if audio is None:
        return None, SAMPLE_RATE
    wave = np.asarray(audio, dtype=np.float32)
    if wave.ndim not in (1, 2) or wave.shape[0] == 0:
        raise error(f"{name}: audio waveform must have shape (N,) or (N, C) with N > 0, got {wave.shape}")
    if not np.isfinite(wave).all():
        raise error(f"{name}: audio waveform contains NaN or inf")
    try:
        sr = int(sample_rate)
    except (TypeError, ValueError) as exc:
        raise error(f"{name}: audio sample rate must be an integer, got {sample_rate!r}") from exc
    if sr <= 0 or sr != sample_rate:
        raise error(f"{name}: audio sample rate must be a positive integer, got {sample_rate!r}")
    return wave, sr


@dataclass
class Animation:
    """A speech-driven animation of one mesh.

    Attributes:
        vertices: (T, V, 3) float32 positions per frame, in the input mesh's frame, units and
            vertex order.
        faces: (F, 3) int64 faces of the input mesh (None for a point cloud).
        fps: frames per second (> 0).
        audio: (N,) float32 mono waveform at ``sample_rate`` Hz (for muxing into video), or None.
        audio_path: path of the audio file the animation was driven by, if any.
        sample_rate: sample rate of ``audio`` in Hz.
        report: what the pipeline decided and measured (JSON-serialisable); empty when read back.
    """

    vertices: np.ndarray
    faces: np.ndarray | None
    fps: float
    audio: np.ndarray | None = None
    audio_path: str | None = None
    sample_rate: int = SAMPLE_RATE
    report: dict[str, Any] = field(default_factory=dict)
    # Set by :meth:`checked`; a checked record is not validated again by the exporters.
    _valid: bool = field(default=False, init=False, repr=False, compare=False)

    @classmethod
    def checked(
        cls,
        vertices: Any,
        faces: Any,
        fps: Any,
        *,
        audio: Any = None,
        audio_path: str | os.PathLike[str] | None = None,
        sample_rate: Any = SAMPLE_RATE,
        report: dict[str, Any] | None = None,
        name: str | os.PathLike[str] = "<animation>",
        require_faces: bool = False,
        error: type[ScanTalkError] = ExportError,
    ) -> Animation:
        """An Animation built from array-likes, validated once.

        Checks: vertices (T, V, 3) numeric and finite (stored float32, C-contiguous); faces (F, 3)
        integer indices in [0, V) (empty -> None); fps finite and > 0; the audio file exists; the
        waveform (N,) or (N, C) finite with a positive integer sample rate (Hz).

        Args:
            name: the file (input or output) named in error messages.
            require_faces: refuse a point cloud (formats that need triangles).
            error: the :class:`~scantalk.errors.ScanTalkError` subclass raised.

        Raises:
            error: naming ``name`` and the problem.
        """
        label = str(name)
        v = _checked_vertices(vertices, label, error)
        f = _checked_faces(faces, v.shape[1], label, error)
        if require_faces and f is None:
            raise error(f"{label}: this format needs triangle faces; got a point cloud "
                        "(use .npz, .pc2, .mdd or a PLY sequence instead)")
        fps_f = _checked_fps(fps, label, error)
        path: str | None = None
        if audio_path is not None and str(audio_path) != "":
            if not Path(audio_path).is_file():
                raise error(f"{label}: audio file {audio_path} does not exist")
            path = str(audio_path)
        wave, sr = _checked_audio(audio, sample_rate, label, error)
        anim = cls(vertices=v, faces=f, fps=fps_f, audio=wave, audio_path=path, sample_rate=sr,
                   report=dict(report or {}))
        anim._valid = True
        return anim

    def validated(self, name: str | os.PathLike[str] = "<animation>", *, require_faces: bool = False) -> Animation:
        """This record if :meth:`checked` built it, else a checked copy.

        A checked record is not scanned again; only the cheap facts that may have changed since
        (faces required, the audio file still there) are re-checked.

        Raises:
            ExportError: naming ``name`` and the problem.
        """
        if not self._valid:
            return Animation.checked(
                self.vertices, self.faces, self.fps, audio=self.audio, audio_path=self.audio_path,
                sample_rate=self.sample_rate, report=self.report, name=name, require_faces=require_faces,
            )
        if require_faces and self.faces is None:
            raise ExportError(f"{name}: this format needs triangle faces; got a point cloud "
                              "(use .npz, .pc2, .mdd or a PLY sequence instead)")
        if self.audio_path and not Path(self.audio_path).is_file():
            raise ExportError(f"{name}: audio file {self.audio_path} does not exist")
        return self

    @property
    def num_frames(self) -> int:
        """T, the number of frames."""
        return int(self.vertices.shape[0])

    @property
    def num_vertices(self) -> int:
        """V, the number of vertices per frame."""
        return int(self.vertices.shape[1])

    @property
    def duration_s(self) -> float:
        """Seconds covered by the animation: T / fps."""
        return self.num_frames / float(self.fps)

    @property
    def has_audio(self) -> bool:
        """True when an audio file or a waveform goes with the animation."""
        return bool(self.audio_path) or self.audio is not None

    def save(self, path: str | Path, *, format: str | None = None, overwrite: bool = False, **options: Any) -> Any:
        """Write the animation; the format comes from the extension of ``path`` or ``format``.

        Options that follow from the user's frame (USD's metres per unit, the video's view axes)
        are filled in from :attr:`report` unless given.

        Returns:
            the exporter's :class:`~scantalk.export.ExportResult` (``.path``, ``.files``, ``.notes``).
        """
        # export imports this module: the record stays usable without loading the exporters.
        from scantalk.export import detect_format, write_animation

        fmt = detect_format(path, format).name
        for key, value in self.format_defaults(fmt).items():
            options.setdefault(key, value)
        return write_animation(path, self, format=format, overwrite=overwrite, **options)

    def format_defaults(self, fmt: str) -> dict[str, Any]:
        """Writer options implied by the alignment in :attr:`report` (units for USD, view axes for video)."""
        transform = self.report.get("alignment", {}).get("transform")
        if transform is None:
            return {}
        scale = float(transform["scale"])
        rotation = np.asarray(transform["rotation"], dtype=np.float64)
        if fmt == "usd":
            return {"meters_per_unit": scale}
        if fmt == "mp4":
            # The model frame looks +z with y up; express those axes in the user's frame.
            options = {"forward": tuple(rotation.T @ [0.0, 0.0, 1.0]), "up": tuple(rotation.T @ [0.0, 1.0, 0.0])}
            focus = self.report.get("face", {}).get("focus")
            if focus is not None:  # frame the face found, not the bounding box (a bust's shoulders)
                options["focus"] = (tuple(focus["centre"]), float(focus["radius"]))
            return options
        return {}
