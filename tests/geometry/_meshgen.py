"""Generated meshes for the I/O, repair and inspect tests (no third-party files)."""

from __future__ import annotations

import numpy as np

from tests.helpers import icosphere


def compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop unreferenced vertices, keeping order."""
    used = np.zeros(len(vertices), bool)
    used[faces.ravel()] = True
    new = np.cumsum(used) - 1
    return vertices[used], new[faces]


def face_with_mouth(scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A head-sized open 'face mask' in the VOCA frame (y up, looking +z): the front part of an
    ellipsoid (0.16 x 0.22 x 0.2 m), with a mouth-shaped hole in the lower front.

    Returns vertices (V, 3) (metres x ``scale``) and outward-oriented faces (F, 3).
    """
    v, f = icosphere(4, 1.0)
    v = v * np.array([0.08, 0.11, 0.10])
    c = v[f].mean(axis=1)
    keep = c[:, 2] > -0.02  # the front: open at the back
    mouth = (np.abs(c[:, 0]) < 0.025) & (np.abs(c[:, 1] + 0.04) < 0.006) & (c[:, 2] > 0)
    v, f = compact(v, f[keep & ~mouth])
    return v * scale, f


def two_spheres() -> tuple[np.ndarray, np.ndarray]:
    """A 642-vertex sphere (radius 0.1) and a 42-vertex 'eyeball' (radius 0.01) beside it,
    both closed and outward: a clean two-component mesh."""
    v1, f1 = icosphere(3, 0.1)
    v2, f2 = icosphere(1, 0.01)
    v2 = v2 + np.array([0.03, 0.02, 0.12])
    return np.concatenate([v1, v2]), np.concatenate([f1, f2 + len(v1)])
