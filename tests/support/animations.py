"""Animations for the exporter tests: a talking sphere and unchecked Animation records."""

from __future__ import annotations

from typing import Any

import numpy as np

from scantalk.animation import Animation
from tests.support.meshes import icosphere


def make_animation(vertices: Any, faces: Any = None, fps: Any = 30.0, *, audio_path: Any = None,
         audio: tuple[Any, Any] | None = None) -> Animation:
    """An UNCHECKED :class:`Animation` (the exporters must do the checking), audio as ``(waveform, Hz)``."""
    wave, rate = (None, 16000) if audio is None else audio
    return Animation(
        vertices=vertices, faces=faces, fps=fps, audio=None if wave is None else np.asarray(wave),
        audio_path=None if audio_path is None else str(audio_path), sample_rate=rate,
    )


def talking_sphere(frames: int = 12, subdivisions: int = 2, radius: float = 0.1,
                   rank: int = 3, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A sphere whose lower front ("mouth") opens and closes: (T, V, 3) float32, (F, 3) int64.

    ``rank`` smooth displacement fields are mixed with smooth per-frame weights, so the
    animation has exactly ``rank`` principal components (plus float32 rounding).
    """
    v, f = icosphere(subdivisions, radius)
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / 30.0
    mouth = np.clip(-v[:, 1] / radius, 0, 1) * np.clip(v[:, 2] / radius, 0, 1)
    fields = []
    for k in range(rank):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        bump = mouth * np.cos((k + 1) * np.pi * v[:, 0] / radius)
        fields.append(bump[:, None] * direction[None, :] * 0.01)
    weights = np.stack([np.sin(2 * np.pi * (1.3 + 0.7 * k) * t + k) for k in range(rank)], 1)
    verts = v[None] + np.einsum("tk,kvc->tvc", weights, np.stack(fields))
    return verts.astype(np.float32), f
