"""A content-addressed cache of pose fits, so that animating the same mesh again skips the fit.

The pose fit (:func:`~scantalk.geometry.face.pose.estimate_pose`) is the slowest step of preparing a
face (about a second on a 5k-vertex mesh); its result depends only on the vertices, the faces, the
seed and the code. Key: SHA-256 over :data:`FORMAT_VERSION`, the seed, the SHA-256 of the source
files of :mod:`scantalk.geometry.face` (any change to the fit invalidates every entry) and the
bytes of the canonical float64 / int64 copies of the arrays (as the operator cache keys them).

Entries are JSON (``<key>.pose.json``, no pickles) beside the operator cache
(:func:`scantalk.geometry.cache.default_cache_dir`), written atomically; an unreadable or
mismatched entry is ignored and rewritten.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from scantalk.atomic import atomic_path
from scantalk.geometry.cache import default_cache_dir, mesh_digest
from scantalk.geometry.face.pose import PoseFit, estimate_pose

__all__ = ["FORMAT_VERSION", "cached_pose", "pose_key"]

log = logging.getLogger(__name__)

#: Bumped when the entry layout changes.
FORMAT_VERSION = 1


@functools.lru_cache(maxsize=1)
def _code_digest() -> str:
    """SHA-256 of the source files of the face package (the code a cached fit came from)."""
    h = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def pose_key(vertices: Any, faces: Any, seed: int = 0) -> str:
    """The hex SHA-256 cache key of a pose fit of this mesh (module docstring)."""
    return mesh_digest(f"scantalk-pose/v{FORMAT_VERSION}/seed={int(seed)}/{_code_digest()}/", vertices, faces)


def _plain(value: Any) -> Any:
    """JSON-ready copies of numpy scalars and arrays inside ``details``."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def _to_json(fit: PoseFit, key: str) -> str:
    d = asdict(fit)
    d["rotation"] = fit.rotation.tolist()
    d["translation"] = fit.translation.tolist()
    return json.dumps({"format_version": FORMAT_VERSION, "key": key, "fit": d}, default=_plain)


def _from_json(text: str, key: str) -> PoseFit | None:
    data = json.loads(text)
    if data.get("format_version") != FORMAT_VERSION or data.get("key") != key:
        return None
    d = dict(data["fit"])
    rotation = np.asarray(d.pop("rotation"), dtype=np.float64)
    translation = np.asarray(d.pop("translation"), dtype=np.float64)
    if rotation.shape != (3, 3) or translation.shape != (3,):
        return None
    fit = PoseFit(rotation=rotation, translation=translation, **d)
    if not (np.isfinite(fit.scale) and np.isfinite(rotation).all() and np.isfinite(translation).all()):
        return None
    return fit


def cached_pose(vertices: np.ndarray, faces: np.ndarray | None = None, *, seed: int = 0,
                cache_dir: str | os.PathLike[str] | None = None) -> PoseFit:
    """:func:`~scantalk.geometry.face.pose.estimate_pose` of the mesh, from the cache when it holds it.

    A hit returns the stored fit with ``details["cache"] = "hit"`` (and ``seconds`` of the original
    fit); a miss runs the fit and stores it (a cache directory that cannot be written is logged and
    skipped: the fit is still returned).
    """
    key = pose_key(vertices, faces, seed)
    path = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    path = path / f"{key}.pose.json"
    if path.is_file():
        try:
            fit = _from_json(path.read_text(), key)
        except (OSError, ValueError, TypeError, KeyError):
            fit = None
        if fit is not None:
            fit.details["cache"] = "hit"
            return fit
    fit = estimate_pose(vertices, faces, seed=seed)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            tmp.write_text(_to_json(fit, key))
    except OSError as exc:
        log.warning("could not write the pose cache entry %s: %s", path, exc)
    return fit
