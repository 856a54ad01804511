"""The reference face: samples of our own procedural head (``assets/reference_face.npz``).

Written by ``scripts/make_reference_face.py`` from ``scantalk.data.synthetic.head`` (seed 0, the
default identity), in the model frame: metres, y up, looking +z, nose tip near (0, -0.012, 0.081).
It is what the pose fit registers scans to and where the landmark fit's landmarks come from.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np

__all__ = ["ReferenceFace", "core_triangles", "reference_face"]


@dataclass(frozen=True)
class ReferenceFace:
    """Arrays of the reference face (see :func:`scantalk.data.synthetic.head.reference_face_arrays`)."""

    core_points: np.ndarray   # (N, 3) central-face surface samples (m)
    core_normals: np.ndarray  # (N, 3)
    profile: np.ndarray       # (M, 2) mid-sagittal section as (z, y), chin to forehead (m)
    landmark_ids: np.ndarray  # (K,) iBUG-68 ids
    landmarks: np.ndarray     # (K, 3)
    nose_tip: np.ndarray      # (3,)

    def landmark(self, ibug_id: int) -> np.ndarray:
        """(3,) position of iBUG-68 landmark ``ibug_id`` (KeyError when the reference lacks it)."""
        hit = np.flatnonzero(self.landmark_ids == ibug_id)
        if hit.size == 0:
            raise KeyError(ibug_id)
        return self.landmarks[hit[0]]


@lru_cache(maxsize=1)
def reference_face() -> ReferenceFace:
    """The reference face, loaded once."""
    with resources.files("scantalk.assets").joinpath("reference_face.npz").open("rb") as fh:
        data = np.load(fh, allow_pickle=False)
        arrays = {k: np.asarray(data[k]) for k in data.files}
    return ReferenceFace(**arrays)


def core_triangles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) bool: the triangles of a model-frame mesh (metres, y up, looking +z, nose tip near the
    reference's) that make the reference face's core: |x| < 6 cm, chin to forehead, front-facing.
    The reference's ``core_points`` are area-uniform samples of these triangles on our procedural head."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    centre = v[f].mean(axis=1)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    with np.errstate(invalid="ignore", divide="ignore"):  # a degenerate triangle is simply not front-facing
        nz = n[:, 2] / np.linalg.norm(n, axis=1)
    return (np.abs(centre[:, 0]) < 0.06) & (centre[:, 1] > -0.11) & (centre[:, 1] < 0.075) & (nz > -0.2)
