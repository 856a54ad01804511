"""Lip and upper-face vertex regions: the published mask files, or regions found on any topology.

Published mask files (``../shared/data/MANIFEST.md``, "masks"), read by :func:`read_vertex_mask`:

* ``FLAME_lips_idx.mat``: MATLAB, variable ``lips_idx``, **1-based** (ScanTalk's LVE mask, 371 ids);
* ``*.npy`` (``upper_mask.npy``, ``mouth_indices.npy``, ``upper_indices.npy`` ...): 0-based indices, or a (V,) boolean
  mask, or (V,) per-vertex weights;
* ``*.txt``: indices separated by commas and/or whitespace (BIWI's ``lve.txt`` / ``fdd.txt``; FLAME
  ``landmarks68.txt``, ``head_idx.txt``), 0-based; a list of V non-integer numbers is read as per-vertex weights
  (MeshTalk's masks) and thresholded;
* ``*.pkl`` (``FLAME_masks.pkl``): a dict region -> indices, read with the restricted unpickler (``key=`` picks one).

Every reader validates the indices against the mesh's vertex count when it is given.

For a topology without masks, :func:`find_lip_and_upper_regions` derives both regions in the VOCA frame (y up,
face looking +z; any scale): the lips around the mouth-opening boundary loop when the mesh has one (the face module's
:func:`~scantalk.geometry.face.features.mouth_opening_loop`, the same finder as inspect and the rig), else around the mouth found on the mid-sagittal profile below the nose tip; the upper
face (forehead, eyes, nose) as the front of the face between the bottom of the nose and the forehead. The result
says which method was used (``derived=True``). numpy / scipy only.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from scantalk.errors import DataError, MeshError
from scantalk.geometry.face.features import mouth_opening_loop, nose_tip_index
from scantalk.geometry.face.units import guess_units
from scantalk.geometry.topology import boundary_loops

__all__ = [
    "read_vertex_mask",
    "read_landmarks",
    "boundary_loops",
    "Regions",
    "find_lip_and_upper_regions",
    "lip_and_upper_regions",
    "load_regions",
    "find_dataset_masks",
    "PUBLISHED_MASKS",
]

#: dataset format -> (lip mask file name, upper-face mask file name), as published
PUBLISHED_MASKS: dict[str, tuple[str, str]] = {
    "vocaset": ("FLAME_lips_idx.mat", "upper_mask.npy"),
    "biwi6": ("mouth_indices.npy", "upper_indices.npy"),
    "multiface": ("mouth_indices.npy", "upper_indices.npy"),
    "biwi": ("lve.txt", "fdd.txt"),
}


# ============================================================================================ readers
def _validate(idx: np.ndarray, path: Path, num_vertices: int | None, one_based: bool) -> np.ndarray:
    if idx.size == 0:
        raise DataError(f"{path}: the mask is empty")
    if idx.min() < 0:
        raise DataError(
            f"{path}: negative vertex index {idx.min()}"
            + (" (a 0-based file read as 1-based? pass one_based=False)" if one_based else "")
        )
    if num_vertices is not None and idx.max() >= num_vertices:
        hint = ""
        if not one_based and idx.max() == num_vertices:
            hint = " (a 1-based MATLAB-style file? pass one_based=True)"
        raise DataError(
            f"{path}: vertex index {idx.max()} is outside the mesh's {num_vertices} vertices: this mask is for "
            f"another topology{hint}"
        )
    return idx


def _numbers_from_text(path: Path) -> np.ndarray:
    text = path.read_text()
    tokens = [t for t in re.split(r"[,\s;]+", text.strip()) if t]
    try:
        return np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError as exc:
        raise DataError(f"{path}: not a list of numbers ({exc})") from exc


def _values_to_indices(
    values: np.ndarray, path: Path, num_vertices: int | None, threshold: float
) -> tuple[np.ndarray, bool]:
    """(indices, was_weights): integer lists are indices; V non-integer values (or bools) are per-vertex weights."""
    a = np.asarray(values).reshape(-1)
    if a.dtype == bool:
        if num_vertices is not None and a.size != num_vertices:
            raise DataError(f"{path}: boolean mask of {a.size} entries for a mesh of {num_vertices} vertices")
        return np.flatnonzero(a), True
    if not np.issubdtype(a.dtype, np.number):
        raise DataError(f"{path}: mask values must be numbers, got {a.dtype}")
    if np.issubdtype(a.dtype, np.integer) or np.all(np.mod(a, 1) == 0):
        return a.astype(np.int64), False
    if num_vertices is not None and a.size != num_vertices:
        raise DataError(
            f"{path}: {a.size} non-integer values: per-vertex weights need exactly {num_vertices} (one per vertex)"
        )
    return np.flatnonzero(a > threshold), True


def read_vertex_mask(
    path: str | Path,
    num_vertices: int | None = None,
    *,
    one_based: bool | None = None,
    key: str | None = None,
    threshold: float = 0.5,
    sort: bool = True,
) -> np.ndarray:
    """Read a published vertex mask as 0-based int64 indices (sorted, unique unless ``sort=False``).

    Args:
        path: ``.mat`` (1-based by default), ``.npy``, ``.txt`` / ``.csv`` (0-based by default) or ``.pkl``.
        num_vertices: the mesh's vertex count: indices are checked against it (DataError when outside).
        one_based: override the file type's convention.
        key: variable of a ``.mat`` file / entry of a ``.pkl`` dict (default: the only one; ``lips_idx``).
        threshold: per-vertex weight files select the vertices whose weight exceeds this.
        sort: sort and deduplicate (landmark files keep their order with ``sort=False``).

    Raises:
        DataError: missing or unreadable file, an empty mask, or indices outside the mesh (names the file).
    """
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: no such mask file")
    ext = p.suffix.lower()
    if ext == ".mat":
        import scipy.io

        try:
            mat = scipy.io.loadmat(str(p))
        except Exception as exc:
            raise DataError(f"{p}: not a readable MATLAB file ({exc})") from exc
        names = [k for k in mat if not k.startswith("__")]
        if key is None:
            key = "lips_idx" if "lips_idx" in names else (names[0] if len(names) == 1 else None)
        if key is None or key not in mat:
            raise DataError(f"{p}: choose the variable with key=: {', '.join(names)}")
        values = np.asarray(mat[key])
        default_one_based = True
    elif ext == ".npy":
        try:
            values = np.load(p, allow_pickle=False)
        except Exception as exc:
            raise DataError(f"{p}: not a readable .npy array ({exc})") from exc
        default_one_based = False
    elif ext in (".txt", ".csv", ".idx"):
        values = _numbers_from_text(p)
        default_one_based = False
    elif ext in (".pkl", ".pickle"):
        from scantalk.data.safe_pickle import load_pickle

        obj = load_pickle(p)
        if isinstance(obj, dict):
            if key is None:
                if len(obj) != 1:
                    raise DataError(f"{p}: choose the region with key=: {', '.join(map(str, obj))}")
                key = next(iter(obj))
            if key not in obj:
                raise DataError(f"{p}: no region {key!r}; it has {', '.join(map(str, obj))}")
            obj = obj[key]
        values = np.asarray(obj)
        default_one_based = False
    else:
        raise DataError(f"{p}: unknown mask file type {ext!r} (expected .mat, .npy, .txt, .csv or .pkl)")
    idx, weights = _values_to_indices(values, p, num_vertices, threshold)
    base1 = default_one_based if one_based is None else one_based
    if base1 and not weights:
        idx = idx - 1
    idx = _validate(idx, p, num_vertices, base1)
    return np.unique(idx) if sort else idx


def read_landmarks(path: str | Path, num_vertices: int | None = None) -> np.ndarray:
    """Landmark vertex ids in file order (e.g. FLAME ``landmarks68.txt``: 68 ids, 48-67 the mouth), 0-based int64."""
    return read_vertex_mask(path, num_vertices, sort=False)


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


def find_dataset_masks(root: str | Path, fmt: str) -> tuple[Path | None, Path | None]:
    """The published mask files of ``fmt`` if they lie in ``root`` or ``root/masks`` (else None)."""
    names = PUBLISHED_MASKS.get("vocaset" if fmt.startswith("vocaset") else fmt)
    if names is None:
        return None, None
    found: list[Path | None] = []
    for name in names:
        hit = None
        for d in (Path(root), Path(root) / "masks", Path(root) / "regions"):
            if (d / name).is_file():
                hit = d / name
                break
        found.append(hit)
    return found[0], found[1]


def load_regions(
    vertices: np.ndarray,
    faces: np.ndarray | None,
    lip_mask: str | Path | None = None,
    upper_mask: str | Path | None = None,
) -> Regions:
    """Regions from mask files where given, derived (and said so) for whichever is missing."""
    nv = int(np.asarray(vertices).shape[0])
    derived = None
    if lip_mask is None or upper_mask is None:
        derived = find_lip_and_upper_regions(vertices, faces)
    lip = read_vertex_mask(lip_mask, nv) if lip_mask is not None else derived.lip_idx  # type: ignore[union-attr]
    upper = read_vertex_mask(upper_mask, nv) if upper_mask is not None else derived.upper_idx  # type: ignore[union-attr]
    return Regions(
        lip,
        upper,
        str(lip_mask) if lip_mask is not None else derived.lip_source,  # type: ignore[union-attr]
        str(upper_mask) if upper_mask is not None else derived.upper_source,  # type: ignore[union-attr]
        derived is not None,
        derived.details if derived is not None else {},
    )
