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
from pathlib import Path
from typing import Any

import numpy as np

from scantalk.animation import Animation
from scantalk.constants import SAMPLE_RATE
from scantalk.errors import ExportError
from scantalk.export._common import (
    ExportResult,
    atomic_file,
)


def write_npz(
    path: str | os.PathLike[str],
    anim: Animation,
    *,
    overwrite: bool = False,
    compress: bool = False,
) -> ExportResult:
    """Write an animation as ``.npz``.

    Args:
        path: output file (``.npz``).
        anim: the animation (vertices (T, V, 3) in the caller's units, faces, fps, audio).
        overwrite: replace an existing file.
        compress: use ``np.savez_compressed`` (smaller, slower).
    """
    dest = Path(path)
    anim = anim.validated(dest)
    arrays: dict[str, np.ndarray] = {
        "vertices": anim.vertices,
        "faces": anim.faces if anim.faces is not None else np.zeros((0, 3), np.int64),
        "fps": np.asarray(anim.fps, dtype=np.float64),
        "audio_path": np.asarray(anim.audio_path or "", dtype=np.str_),
    }
    if anim.audio is not None:
        arrays["audio"] = anim.audio
        arrays["audio_sample_rate"] = np.asarray(anim.sample_rate, dtype=np.int64)
    save = np.savez_compressed if compress else np.savez
    with atomic_file(dest, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as fh:
            save(fh, **arrays)
    return ExportResult(dest, "npz", [dest])


def read_npz(path: str | os.PathLike[str]) -> Animation:
    """Read an ``.npz`` written by :func:`write_npz` (no pickles) as an :class:`Animation`.

    The record is checked like any writer input (shapes, finiteness, face indices); its
    ``audio_path`` is returned as stored, whether or not the file still exists there.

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
    audio = d.get("audio")
    anim = Animation.checked(
        d["vertices"], d["faces"], d["fps"], audio=audio,
        sample_rate=int(d.get("audio_sample_rate", 0)) if audio is not None else SAMPLE_RATE, name=p,
    )
    anim.audio_path = str(d.get("audio_path", "")) or None
    return anim
