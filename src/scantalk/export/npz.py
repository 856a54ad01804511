"""NumPy ``.npz`` export: the project's contract format.

Keys (all plain arrays, no pickles; ``np.load(path, allow_pickle=False)`` works):

* ``vertices`` (T, V, 3) float32, in the caller's frame and units;
* ``faces`` (F, 3) int64 (``(0, 3)`` for a point cloud);
* ``fps`` float64 scalar;
* ``audio_path`` str scalar (``""`` when there is no audio file);
* ``audio`` (N,) float32 and ``audio_sample_rate`` int64 scalar, only when a waveform is given.
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scantalk.errors import ExportError
from scantalk.export._common import (
    ExportResult,
    atomic_file,
    validate_animation,
    validate_audio,
)


def write_npz(
    path: str | os.PathLike[str],
    vertices: np.ndarray,
    faces: np.ndarray | None,
    fps: float,
    *,
    audio_path: str | os.PathLike[str] | None = None,
    audio: tuple[np.ndarray, int] | None = None,
    overwrite: bool = False,
    compress: bool = False,
) -> ExportResult:
    """Write an animation as ``.npz``.

    Args:
        path: output file (``.npz``).
        vertices: (T, V, 3) positions per frame (stored float32).
        faces: (F, 3) int triangle indices or None.
        fps: frames per second.
        audio_path: audio file to record (stored as given, as a string).
        audio: optional ``(waveform (N,) float32, sample_rate)`` stored alongside.
        overwrite: replace an existing file.
        compress: use ``np.savez_compressed`` (smaller, slower).
    """
    dest = Path(path)
    anim = validate_animation(vertices, faces, fps, path=dest)
    aud = validate_audio(audio_path, audio, path=dest)
    arrays: dict[str, np.ndarray] = {
        "vertices": anim.vertices,
        "faces": anim.faces if anim.faces is not None else np.zeros((0, 3), np.int64),
        "fps": np.asarray(anim.fps, dtype=np.float64),
        "audio_path": np.asarray(str(aud.path) if aud.path is not None else "", dtype=np.str_),
    }
    if aud.waveform is not None:
        arrays["audio"] = aud.waveform
        arrays["audio_sample_rate"] = np.asarray(aud.sample_rate, dtype=np.int64)
    save = np.savez_compressed if compress else np.savez
    with atomic_file(dest, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as fh:
            save(fh, **arrays)
    return ExportResult(dest, "npz", [dest])


@dataclass(frozen=True)
class NpzAnimation:
    """An animation read back from ``.npz`` (see the module doc for the keys)."""

    vertices: np.ndarray
    faces: np.ndarray
    fps: float
    audio_path: str
    audio: np.ndarray | None
    audio_sample_rate: int


def read_npz(path: str | os.PathLike[str]) -> NpzAnimation:
    """Read an ``.npz`` written by :func:`write_npz` (no pickles).

    Raises:
        ExportError: missing file, not an npz, or missing / malformed keys.
    """
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as data:
            d: dict[str, Any] = {k: data[k] for k in data.files}
    except FileNotFoundError as exc:
        raise ExportError(f"{p}: no such file") from exc
    except (ValueError, OSError, zipfile.BadZipFile) as exc:
        raise ExportError(f"{p}: not a readable .npz file ({exc})") from exc
    for key in ("vertices", "faces", "fps"):
        if key not in d:
            raise ExportError(f"{p}: missing key {key!r} (has {sorted(d)})")
    v = d["vertices"]
    if v.ndim != 3 or v.shape[2] != 3:
        raise ExportError(f"{p}: 'vertices' must have shape (T, V, 3), got {v.shape}")
    return NpzAnimation(
        vertices=v,
        faces=d["faces"],
        fps=float(d["fps"]),
        audio_path=str(d.get("audio_path", "")),
        audio=d.get("audio"),
        audio_sample_rate=int(d.get("audio_sample_rate", 0)),
    )
