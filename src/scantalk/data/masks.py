"""Published lip / upper-face mask files (``../shared/data/MANIFEST.md``, "masks"), read by :func:`read_vertex_mask`:

* ``FLAME_lips_idx.mat``: MATLAB, variable ``lips_idx``, **1-based** (ScanTalk's LVE mask, 371 ids);
* ``*.npy`` (``upper_mask.npy``, ``mouth_indices.npy``, ``upper_indices.npy`` ...): 0-based indices, or a (V,) boolean
  mask, or (V,) per-vertex weights;
* ``*.txt``: indices separated by commas and/or whitespace (BIWI's ``lve.txt`` / ``fdd.txt``; FLAME
  ``landmarks68.txt``, ``head_idx.txt``), 0-based; a list of V non-integer numbers is read as per-vertex weights
  (MeshTalk's masks) and thresholded;
* ``*.pkl`` (``FLAME_masks.pkl``): a dict region -> indices, read with the restricted unpickler (``key=`` picks one).

Every reader validates the indices against the mesh's vertex count when it is given. :func:`load_regions` reads
the files where given and derives the missing regions on the mesh (:mod:`scantalk.geometry.regions`).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import scipy.io

from scantalk.errors import DataError
from scantalk.geometry.regions import Regions, find_lip_and_upper_regions
from scantalk.safe_pickle import load_pickle

__all__ = ["read_vertex_mask", "read_landmarks", "find_dataset_masks", "load_regions", "PUBLISHED_MASKS"]

#: dataset format -> (lip mask file name, upper-face mask file name), as published
PUBLISHED_MASKS: dict[str, tuple[str, str]] = {
    "vocaset": ("FLAME_lips_idx.mat", "upper_mask.npy"),
    "biwi6": ("mouth_indices.npy", "upper_indices.npy"),
    "multiface": ("mouth_indices.npy", "upper_indices.npy"),
    "biwi": ("lve.txt", "fdd.txt"),
}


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
