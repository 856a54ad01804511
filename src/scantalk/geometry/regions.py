"""Lip and upper-face vertex regions found on any topology (the published mask FILES are read by
:mod:`scantalk.data.masks`).

For a topology without masks, :func:`find_lip_and_upper_regions` derives both regions in the VOCA frame (y up,
face looking +z; any scale): the lips around the mouth-opening boundary loop when the mesh has one (the face module's
:func:`~scantalk.geometry.face.features.mouth_opening_loop`, the same finder as inspect and the rig), else around the mouth found on the mid-sagittal profile below the nose tip; the upper
face (forehead, eyes, nose) as the front of the face between the bottom of the nose and the forehead. The result
says which method was used (``derived=True``). numpy / scipy only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from scantalk.errors import MeshError
from scantalk.geometry.face.features import mouth_opening_loop, nose_tip_index
from scantalk.geometry.face.units import guess_units
from scantalk.geometry.topology import boundary_loops

__all__ = [
    "boundary_loops",
    "Regions",
    "find_lip_and_upper_regions",
    "lip_and_upper_regions",
]


# ============================================================================================ topology helpers
def _edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unique undirected edges (E, 2) sorted, number of faces using each)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.sort(e, axis=1)
    return np.unique(e, axis=0, return_counts=True)


def _components(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    f = np.asarray(faces, dtype=np.int64)
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    adj = sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(num_vertices, num_vertices))
    return connected_components(adj, directed=False)[1]


# ============================================================================================ derivation
@dataclass
class Regions:
    """Lip and upper-face vertex indices with where they came from.

    Attributes:
        lip_idx: (L,) int64 0-based lip vertices (LVE mask).
        upper_idx: (U,) int64 0-based upper-face vertices (FDD mask).
        lip_source, upper_source: the mask file, or ``derived:<method>``.
        derived: True when either region was found automatically rather than read from a file.
        details: landmarks found (nose tip, mouth centre ...), JSON-serialisable.
    """

    lip_idx: np.ndarray
    upper_idx: np.ndarray
    lip_source: str
    upper_source: str
    derived: bool
    details: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "lip_mask": self.lip_source, "upper_mask": self.upper_source, "derived": self.derived,
            "lip_vertices": int(self.lip_idx.size), "upper_vertices": int(self.upper_idx.size), **self.details,
        }


def _mouth_from_profile(v: np.ndarray, cand: np.ndarray, tip: int, diag: float) -> tuple[np.ndarray, float]:
    """Mouth centre from the mid-sagittal profile below the nose tip: the concavity between the two lips."""
    t = v[tip]
    strip = cand[(np.abs(v[cand, 0] - t[0]) < 0.02 * diag) & (v[cand, 1] < t[1]) & (v[cand, 1] > t[1] - 0.3 * diag)]
    strip = strip[v[strip, 2] > t[2] - 0.25 * diag]
    if strip.size < 8:
        return np.array([t[0], t[1] - 0.1 * diag, t[2] - 0.04 * diag]), 0.1 * diag
    nb = 48
    edges = np.linspace(t[1] - 0.3 * diag, t[1], nb + 1)
    bins = np.clip(np.digitize(v[strip, 1], edges) - 1, 0, nb - 1)
    prof = np.full(nb, -np.inf)
    np.maximum.at(prof, bins, v[strip, 2])
    valid = np.isfinite(prof)
    ys = 0.5 * (edges[:-1] + edges[1:])
    prof = np.interp(ys, ys[valid], prof[valid])
    prof = np.convolve(np.pad(prof, 1, mode="edge"), np.ones(3) / 3, mode="valid")
    # walk down from the nose (index nb-1 is just below the tip): find local maxima (lips, chin)
    z = prof[::-1]
    y = ys[::-1]
    maxima = [i for i in range(1, nb - 1) if z[i] >= z[i - 1] and z[i] > z[i + 1]]
    maxima = [i for i in maxima if y[i] < t[1] - 0.02 * diag]
    if len(maxima) >= 2:
        a, b = maxima[0], maxima[1]
        mid = a + int(np.argmin(z[a : b + 1]))
        d = t[1] - y[mid]
        return np.array([t[0], y[mid], z[mid]]), float(d)
    i = maxima[0] if maxima else int(nb * 0.35)
    return np.array([t[0], y[i], z[i]]), float(t[1] - y[i])


def find_lip_and_upper_regions(
    vertices: np.ndarray,
    faces: np.ndarray | None,
    *,
    lip_scale: float = 1.0,
) -> Regions:
    """Derive lip and upper-face regions on any face mesh in the VOCA frame (y up, face looking +z, any scale).

    Args:
        vertices: (V, 3) positions.
        faces: (F, 3) triangles (None: a point cloud; the mouth is then found on the profile).
        lip_scale: grows (> 1) or shrinks the lip region.

    Returns:
        :class:`Regions` with ``derived=True``; ``details`` names the method (``mouth-loop`` or ``profile``) and
        the landmarks found.

    Raises:
        MeshError: too few vertices to find a face.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 20:
        raise MeshError(f"cannot find face regions on an array of shape {v.shape}")
    f = None if faces is None or len(faces) == 0 else np.asarray(faces, dtype=np.int64)
    diag = float(np.linalg.norm(np.ptp(v, axis=0)))
    # the face module's finders work in metres: scale a mesh in cm / mm for them (indices do not change)
    to_m = guess_units(v).scale_to_metres or 1.0
    vm = v * to_m
    loop = mouth_opening_loop(vm, f) if f is not None else None
    if f is not None:
        labels = _components(f, v.shape[0])
        face_label = labels[loop[0]] if loop is not None else int(np.argmax(np.bincount(labels)))
        comp = np.flatnonzero(labels == face_label)
    else:
        comp = np.arange(v.shape[0])
    tip = nose_tip_index(vm, comp)
    if loop is not None:
        p = v[loop]
        mouth = p.mean(axis=0)
        mouth_w = float(np.ptp(p[:, 0]))
        d = float(v[tip, 1] - mouth[1])
        # lips: vertices near the opening, within an ellipse around it, in front of the mouth corners
        from scipy.spatial import cKDTree

        r = 0.32 * mouth_w * lip_scale
        near = cKDTree(p).query(v[comp], k=1)[0] < r
        front = v[comp, 2] > p[:, 2].min() - 0.2 * mouth_w
        lip = comp[near & front]
        method = "mouth-loop"
    else:
        mouth, d = _mouth_from_profile(v, comp, tip, diag)
        dx = (v[comp, 0] - mouth[0]) / (1.2 * d * lip_scale)
        dy = (v[comp, 1] - mouth[1]) / (np.where(v[comp, 1] > mouth[1], 0.5, 0.65) * d * lip_scale)
        front = v[comp, 2] > mouth[2] - 0.8 * d
        lip = comp[(dx**2 + dy**2 <= 1.0) & front]
        method = "profile"
    t = v[tip]
    d = max(d, 1e-9)
    # all components (eyeballs move with the upper face: FLAME's upper_mask.npy includes them)
    upper = np.flatnonzero(
        (v[:, 1] >= t[1] - 0.36 * d)
        & (v[:, 1] <= t[1] + 2.05 * d)
        & (np.abs(v[:, 0] - t[0]) <= 1.85 * d)
        & (v[:, 2] >= t[2] - 2.1 * d)
    )
    if lip.size == 0 or upper.size == 0:
        raise MeshError("could not find the lip / upper-face regions: is the mesh in the VOCA frame (y up, +z front)?")
    details = {
        "method": method,
        "nose_tip_vertex": int(tip),
        "mouth_centre": [float(x) for x in mouth],
        "nose_to_mouth": float(d),
    }
    return Regions(np.unique(lip), np.unique(upper), f"derived:{method}", f"derived:{method}", True, details)


def lip_and_upper_regions(
    mesh_or_vertices: Any, faces: np.ndarray | None = None, **kwargs: Any
) -> tuple[np.ndarray, np.ndarray]:
    """(lip_idx, upper_idx) found on any topology (see :func:`find_lip_and_upper_regions`); accepts a Mesh."""
    if hasattr(mesh_or_vertices, "vertices"):
        faces = mesh_or_vertices.faces if faces is None else faces
        mesh_or_vertices = mesh_or_vertices.vertices
    r = find_lip_and_upper_regions(mesh_or_vertices, faces, **kwargs)
    return r.lip_idx, r.upper_idx
