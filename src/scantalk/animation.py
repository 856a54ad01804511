"""The one animation record: what the pipeline returns, every exporter writes and the npz reader returns.

An :class:`Animation` is a mesh sequence in the user's frame: (T, V, 3) float32 vertices in the
input mesh's own units and vertex order, its faces, a frame rate, and optionally the speech that
drives it (a waveform and/or the path of the audio file) and the pipeline's report.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scantalk.constants import SAMPLE_RATE
from scantalk.errors import ExportError


@dataclass
class Animation:
    """A speech-driven animation of one mesh.

    Attributes:
        vertices: (T, V, 3) float32 positions per frame, in the input mesh's frame, units and
            vertex order.
        faces: (F, 3) int64 faces of the input mesh (None for a point cloud).
        fps: frames per second (> 0).
        audio: (N,) float32 mono waveform at ``sample_rate`` Hz (for muxing into video), or None.
        audio_path: absolute path of the audio file the animation was driven by, if any.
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

    @classmethod
    def checked(
        cls,
        vertices: Any,
        faces: Any,
        fps: Any,
        *,
        audio: Any = None,
        audio_path: str | os.PathLike[str] | None = None,
        sample_rate: int = SAMPLE_RATE,
        report: dict[str, Any] | None = None,
        name: str | os.PathLike[str] = "<animation>",
        require_faces: bool = False,
    ) -> Animation:
        """An Animation built from array-likes, validated once (shapes, dtypes, finiteness, face indices).

        Raises:
            ExportError: naming ``name`` and the problem.
        """
        from scantalk.export._common import validate_animation, validate_audio

        anim = validate_animation(vertices, faces, fps, path=name, require_faces=require_faces)
        aud = validate_audio(audio_path, (audio, sample_rate) if audio is not None else None, path=name)
        return cls(
            vertices=anim.vertices,
            faces=anim.faces,
            fps=anim.fps,
            audio=aud.waveform,
            audio_path=str(aud.path) if aud.path is not None else None,
            sample_rate=int(aud.sample_rate) if aud.waveform is not None else int(sample_rate),
            report=dict(report or {}),
        )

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

    def save(self, path: str | Path, *, format: str | None = None, overwrite: bool = False, **options: Any) -> Any:
        """Write the animation; the format comes from the extension of ``path`` or ``format``.

        Options that follow from the user's frame (USD's metres per unit, the video's view axes)
        are filled in from :attr:`report` unless given.

        Returns:
            the exporter's :class:`~scantalk.export.ExportResult` (``.path``, ``.files``, ``.notes``).
        """
        # export imports this module; importing it here keeps the record usable without exporters.
        from scantalk.export import detect_format, write_animation

        fmt = detect_format(path, format).name
        for key, value in self.format_defaults(fmt).items():
            options.setdefault(key, value)
        audio = (self.audio, self.sample_rate) if self.audio is not None else None
        return write_animation(
            path, self.vertices, self.faces, self.fps, audio_path=self.audio_path, audio=audio,
            format=format, overwrite=overwrite, **options,
        )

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

