"""Synthetic animations for the exporter tests (generated, no third-party files)."""

from __future__ import annotations

import numpy as np

from tests.helpers import icosphere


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
