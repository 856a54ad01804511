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

__all__ = ["ReferenceFace", "reference_face"]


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
