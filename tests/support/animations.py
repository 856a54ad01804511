"""Animation records for the exporter tests."""

from __future__ import annotations

from typing import Any

import numpy as np

from scantalk.animation import Animation


def make_animation(vertices: Any, faces: Any = None, fps: Any = 30.0, *, audio_path: Any = None,
         audio: tuple[Any, Any] | None = None) -> Animation:
    """An UNCHECKED :class:`Animation` (the exporters must do the checking), audio as ``(waveform, Hz)``."""
    wave, rate = (None, 16000) if audio is None else audio
    return Animation(
        vertices=vertices, faces=faces, fps=fps, audio=None if wave is None else np.asarray(wave),
        audio_path=None if audio_path is None else str(audio_path), sample_rate=rate,
    )
