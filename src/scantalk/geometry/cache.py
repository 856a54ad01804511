"""Content-addressed, pickle-free, crash- and concurrency-safe cache of surface operators.

Key: SHA-256 over ``FORMAT_VERSION``, ``k_eig``, ``method``, ``eps_mode`` and the bytes of a
canonical copy of the input: vertices as C-contiguous little-endian **float64** (V, 3) and faces
as C-contiguous little-endian int64 (F, 3) (or the marker "cloud" for a point cloud). So:

* float32 and float64 inputs hit the same entry when they hold the same numbers (a float32
  mesh is cast exactly to float64 first; a float64 mesh that is not float32-representable is a
  different mesh, and gets its own entry, as its operators do differ);
* Fortran-ordered, non-contiguous, strided or big-endian arrays hit the entry of their
  contiguous copy;
* the *requested* method is keyed ("auto" resolves deterministically from the content).

Location: ``cache_dir`` argument, else ``$SCANTALK_CACHE_DIR``, else
``platformdirs.user_cache_dir("scantalk") / "operators"``. One ``<key>.npz`` per entry, written
with :func:`numpy.savez` and read with ``allow_pickle=False`` (sparse matrices as CSR
``data/indices/indptr`` arrays, metadata as a JSON string). Each entry stores the SHA-256 of
its own arrays; a truncated, corrupted or mismatched entry (bad zip, bad checksum, wrong key,
shapes or dtypes) is deleted and recomputed. Writes go to a temporary file in the same
directory followed by :func:`os.replace`, so readers only ever see complete entries; a
per-key :class:`filelock.FileLock` lets concurrent processes compute an entry once (the others
wait and then read it), and writers stay correct even without the lock.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from scantalk.atomic import atomic_path
from scantalk.errors import MeshError
from scantalk.geometry.operators import (
    EpsMode,
    Method,
    SurfaceOperators,
    compute_operators,
    validate_inputs,
)

__all__ = ["FORMAT_VERSION", "OperatorCache", "default_cache_dir", "get_operators", "mesh_digest", "operator_key"]

#: Bumped whenever the operators or the file layout change (old entries are then ignored).
FORMAT_VERSION = 1

_ARRAYS = ("mass", "evals", "evecs", "frames")
_SPARSE = ("laplacian", "grad_x", "grad_y")
_LOCK_TIMEOUT_S = 600.0


def default_cache_dir() -> Path:
    """``$SCANTALK_CACHE_DIR`` if set, else ``<user cache dir>/scantalk/operators``."""
    env = os.environ.get("SCANTALK_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    import platformdirs

    return Path(platformdirs.user_cache_dir("scantalk")) / "operators"


def _canonical(vertices: Any, faces: Any) -> tuple[np.ndarray, np.ndarray | None]:
    v = np.ascontiguousarray(np.asarray(vertices), dtype="<f8")
    if faces is None:
        return v, None
    f = np.asarray(faces)
    if f.size == 0:
        return v, None
    if not np.issubdtype(f.dtype, np.integer):
        # validated (integral) later by compute_operators; here only the key needs it
        if not (np.all(np.isfinite(f)) and np.all(np.mod(f, 1) == 0)):
            raise MeshError("face indices must be integers")
    return v, np.ascontiguousarray(f, dtype="<i8")


def mesh_digest(prefix: str, vertices: Any, faces: Any) -> str:
    """Hex SHA-256 of ``prefix`` and the canonical bytes of a mesh (float64 vertices, int64 faces or
    the marker "cloud"): the content part of every cache key."""
    v, f = _canonical(vertices, faces)
    h = hashlib.sha256()
    h.update(prefix.encode())
    h.update(f"V={v.shape}".encode())
    h.update(v.reshape(-1).view(np.uint8).data)
    if f is None:
        h.update(b"cloud")
    else:
        h.update(f"F={f.shape}".encode())
        h.update(f.reshape(-1).view(np.uint8).data)
    return h.hexdigest()


def operator_key(
    vertices: Any, faces: Any, k_eig: int = 128, *, method: str = "auto", eps_mode: str = "reference"
) -> str:
    """The hex SHA-256 cache key of an operator request (module docstring)."""
    return mesh_digest(f"scantalk-operators/v{FORMAT_VERSION}/k={int(k_eig)}/{method}/{eps_mode}/", vertices, faces)


def _digest(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.reshape(-1).view(np.uint8).data)
    return h.hexdigest()


def _to_arrays(ops: SurfaceOperators) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {name: np.ascontiguousarray(getattr(ops, name)) for name in _ARRAYS}
    for name in _SPARSE:
        m = sp.csr_matrix(getattr(ops, name))
        out[f"{name}_data"] = np.ascontiguousarray(m.data, dtype=np.float64)
        out[f"{name}_indices"] = np.ascontiguousarray(m.indices, dtype=np.int64)
        out[f"{name}_indptr"] = np.ascontiguousarray(m.indptr, dtype=np.int64)
    return out


class OperatorCache:
    """A directory of cached :class:`SurfaceOperators` (see the module docstring).

    Args:
        directory: where entries live; default :func:`default_cache_dir`.
    """

    def __init__(self, directory: str | os.PathLike[str] | None = None) -> None:
        self.directory = Path(directory).expanduser() if directory is not None else default_cache_dir()

    # -- paths ---------------------------------------------------------------------------------
    def path_for(self, key: str) -> Path:
        """The file of the entry with this key."""
        return self.directory / f"{key}.npz"

    # -- read / write --------------------------------------------------------------------------
    def load(self, key: str) -> SurfaceOperators | None:
        """The entry for ``key``, or None when it is missing or invalid (invalid ones are deleted)."""
        path = self.path_for(key)
        if not path.is_file():
            return None
        try:
            ops = self._read(path, key)
        except Exception:  # noqa: BLE001 - any unreadable entry is recomputed
            ops = None
        if ops is None:
            try:
                path.unlink()
            except OSError:
                pass
        return ops

    def _read(self, path: Path, key: str) -> SurfaceOperators | None:
        with np.load(path, allow_pickle=False) as z:
            data = {name: z[name] for name in z.files}
        meta = json.loads(str(data.pop("meta")[()]))
        checksum = str(data.pop("checksum")[()])
        if meta.get("format_version") != FORMAT_VERSION or meta.get("key") != key:
            return None
        if _digest(data) != checksum:
            return None
        V = int(meta["num_vertices"])
        k = int(meta["k_eig"])
        if (
            data["mass"].shape != (V,)
            or data["evals"].shape != (k,)
            or data["evecs"].shape != (V, k)
            or data["frames"].shape != (V, 3, 3)
        ):
            return None
        mats = {}
        for name in _SPARSE:
            indptr = data[f"{name}_indptr"]
            if indptr.shape != (V + 1,):
                return None
            mats[name] = sp.csr_matrix(
                (data[f"{name}_data"], data[f"{name}_indices"], indptr), shape=(V, V)
            )
        return SurfaceOperators(
            mass=data["mass"],
            evals=data["evals"],
            evecs=data["evecs"],
            laplacian=mats["laplacian"],
            grad_x=mats["grad_x"],
            grad_y=mats["grad_y"],
            frames=data["frames"],
            method=str(meta["method"]),
            eps_mode=str(meta["eps_mode"]),
            k_eig=k,
            warnings=tuple(meta.get("warnings", ())),
            report={**meta.get("report", {}), "cache": {"hit": True, "path": str(path)}},
        )

    def store(self, key: str, ops: SurfaceOperators) -> Path:
        """Write ``ops`` atomically as the entry for ``key``; returns its path."""
        self.directory.mkdir(parents=True, exist_ok=True)
        arrays = _to_arrays(ops)
        meta = {
            "format_version": FORMAT_VERSION,
            "key": key,
            "num_vertices": ops.num_vertices,
            "k_eig": int(ops.k_eig),
            "method": ops.method,
            "eps_mode": ops.eps_mode,
            "warnings": list(ops.warnings),
            "report": _jsonable(ops.report),
        }
        path = self.path_for(key)
        with atomic_path(path, fsync=True) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, meta=np.array(json.dumps(meta)), checksum=np.array(_digest(arrays)), **arrays)
        return path

    # -- the public API ------------------------------------------------------------------------
    def get(
        self,
        vertices: Any,
        faces: Any,
        k_eig: int = 128,
        *,
        method: Method = "auto",
        eps_mode: EpsMode = "reference",
    ) -> SurfaceOperators:
        """Cached :func:`~scantalk.geometry.operators.compute_operators` (same arguments)."""
        v, f = validate_inputs(vertices, faces)
        key = operator_key(v, f, k_eig, method=method, eps_mode=eps_mode)
        ops = self.load(key)
        if ops is not None:
            return ops
        lock = self._lock(key)
        try:
            if lock is not None:
                lock.acquire(timeout=_LOCK_TIMEOUT_S)
        except Exception:  # noqa: BLE001 - timeout or unusable lock file: compute without it
            lock = None
        try:
            ops = self.load(key)  # another process may have written it while we waited
            if ops is not None:
                return ops
            ops = compute_operators(v, f, k_eig, method=method, eps_mode=eps_mode)
            try:
                self.store(key, ops)
            except OSError as exc:  # read-only or full disk: the result is still valid
                ops.report.setdefault("cache", {})["error"] = f"could not write the cache entry: {exc}"
            return ops
        finally:
            if lock is not None:
                lock.release()

    def put(
        self,
        vertices: Any,
        faces: Any,
        ops: SurfaceOperators,
        k_eig: int | None = None,
        *,
        method: Method = "auto",
        eps_mode: EpsMode | None = None,
    ) -> Path:
        """Store ``ops`` as the entry of this mesh and request (``k_eig`` defaults to the k that
        was requested when ``ops`` was computed) and return the entry's path."""
        if k_eig is None:
            k_eig = int(ops.report.get("eigen", {}).get("k_requested", ops.k_eig))
        v, f = validate_inputs(vertices, faces)
        key = operator_key(v, f, k_eig, method=method, eps_mode=eps_mode or ops.eps_mode)
        return self.store(key, ops)

    def clear(self) -> int:
        """Delete every entry (and stray temporary files); returns the number of entries deleted."""
        if not self.directory.is_dir():
            return 0
        n = 0
        for p in self.directory.iterdir():
            if p.suffix == ".npz" or p.name.endswith(".tmp") or p.name.endswith(".lock"):
                try:
                    p.unlink()
                    n += p.suffix == ".npz"
                except OSError:
                    pass
        return n

    def _lock(self, key: str) -> Any:
        try:
            import filelock

            self.directory.mkdir(parents=True, exist_ok=True)
            return filelock.FileLock(str(self.directory / f"{key}.lock"))
        except Exception:  # noqa: BLE001 - no filelock or unwritable directory
            return None


def _jsonable(obj: Any) -> Any:
    """``obj`` with numpy scalars/arrays turned into plain JSON values."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def get_operators(
    vertices: Any,
    faces: Any,
    k_eig: int = 128,
    *,
    method: Method = "auto",
    eps_mode: EpsMode = "reference",
    cache_dir: str | os.PathLike[str] | None = None,
) -> SurfaceOperators:
    """:func:`~scantalk.geometry.operators.compute_operators` through the operator cache.

    Args and returns as :func:`compute_operators`; ``cache_dir`` overrides the location
    (default ``$SCANTALK_CACHE_DIR`` or the user cache directory).
    """
    return OperatorCache(cache_dir).get(vertices, faces, k_eig, method=method, eps_mode=eps_mode)
