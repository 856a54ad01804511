"""Shared helpers of the exporters: input validation and atomic file / folder writes.

Every writer goes through :func:`atomic_file` or :func:`atomic_folder`: the data is written
to a hidden temporary file (or folder) in the destination directory and moved into place
with :func:`os.replace` only once it is complete, so a failed or interrupted export never
leaves a half-written file under the requested name.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scantalk.errors import ExportError


@dataclass
class ExportResult:
    """What a writer produced.

    Attributes:
        path: the file or folder written.
        format: the format name (a key of ``scantalk.export.FORMATS``).
        files: every file written (one for single-file formats, one per frame for sequences).
        notes: human-readable remarks (e.g. "audio referenced, not embedded").
        info: format-specific numbers (e.g. glTF morph-target count and reconstruction error).
    """

    path: Path
    format: str
    files: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)

    def __fspath__(self) -> str:
        return str(self.path)

    @property
    def size_bytes(self) -> int:
        """Total size on disk of :attr:`files`, in bytes."""
        return int(sum(f.stat().st_size for f in self.files if f.exists()))


@dataclass(frozen=True)
class Animation:
    """Validated writer input (internal to the exporters).

    Attributes:
        vertices: (T, V, 3) float32 positions per frame, in the caller's units.
        faces: (F, 3) int64 triangle indices, or None for a point cloud.
        fps: frames per second (> 0).
    """

    vertices: np.ndarray
    faces: np.ndarray | None
    fps: float

    @property
    def num_frames(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[1])

    @property
    def duration(self) -> float:
        """Seconds covered by the animation: T / fps."""
        return self.num_frames / self.fps


def validate_animation(
    vertices: Any, faces: Any, fps: Any, *, path: str | os.PathLike[str] = "<output>",
    require_faces: bool = False,
) -> Animation:
    """Check and normalise writer input.

    Args:
        vertices: (T, V, 3) array-like of finite positions (any float dtype; stored as float32).
        faces: (F, 3) integer array-like of vertex indices in [0, V), or None.
        fps: frames per second, finite and > 0.
        path: output path, used in error messages.
        require_faces: raise when ``faces`` is None or empty (formats that need triangles).

    Raises:
        ExportError: naming ``path`` and the problem.
    """
    name = str(path)
    try:
        v = np.asarray(vertices)
    except Exception as exc:  # noqa: BLE001 - anything not array-like
        raise ExportError(f"{name}: vertices are not an array ({exc})") from exc
    if v.ndim == 2 and v.shape[-1] == 3:
        raise ExportError(f"{name}: vertices must have shape (T, V, 3), got {v.shape} "
                          "(a single frame? add a leading axis: vertices[None])")
    if v.ndim != 3 or v.shape[2] != 3:
        raise ExportError(f"{name}: vertices must have shape (T, V, 3), got {v.shape}")
    if v.shape[0] == 0:
        raise ExportError(f"{name}: the animation has no frames (T == 0)")
    if v.shape[1] == 0:
        raise ExportError(f"{name}: the animation has no vertices (V == 0)")
    if not (np.issubdtype(v.dtype, np.floating) or np.issubdtype(v.dtype, np.integer)):
        raise ExportError(f"{name}: vertices must be numeric, got dtype {v.dtype}")
    v = np.ascontiguousarray(v, dtype=np.float32)
    finite = np.isfinite(v).all(axis=(1, 2))
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise ExportError(f"{name}: vertices contain NaN or inf in {bad.size} frame(s), "
                          f"first at frame {int(bad[0])}")
    try:
        fps_f = float(fps)
    except (TypeError, ValueError) as exc:
        raise ExportError(f"{name}: fps must be a number, got {fps!r}") from exc
    if not np.isfinite(fps_f) or fps_f <= 0:
        raise ExportError(f"{name}: fps must be finite and > 0, got {fps!r}")
    f: np.ndarray | None = None
    if faces is not None:
        f = np.asarray(faces)
        if f.size == 0:
            f = None
        else:
            if f.ndim != 2 or f.shape[1] != 3:
                raise ExportError(f"{name}: faces must have shape (F, 3), got {f.shape}")
            if not np.issubdtype(f.dtype, np.integer):
                if not np.issubdtype(f.dtype, np.floating) or not np.all(np.mod(f, 1) == 0):
                    raise ExportError(f"{name}: face indices must be integers, got dtype {f.dtype}")
            f = np.ascontiguousarray(f, dtype=np.int64)
            lo, hi = int(f.min()), int(f.max())
            if lo < 0 or hi >= v.shape[1]:
                raise ExportError(f"{name}: face indices out of range [0, {v.shape[1]}): "
                                  f"min {lo}, max {hi}")
    if require_faces and f is None:
        raise ExportError(f"{name}: this format needs triangle faces; got a point cloud "
                          "(use .npz, .pc2, .mdd or a PLY sequence instead)")
    return Animation(v, f, fps_f)


def check_destination(path: Path, overwrite: bool) -> None:
    """Refuse an existing output unless ``overwrite``; require a writable existing parent folder.

    Raises:
        ExportError: the output exists (suggests --overwrite), or its folder is missing or
            not writable.
    """
    if path.exists() or path.is_symlink():
        if not overwrite:
            raise ExportError(f"{path}: already exists; pass overwrite=True (--overwrite) "
                              "to replace it")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        raise ExportError(f"{path}: the output folder {parent} does not exist; create it first")
    if not parent.is_dir():
        raise ExportError(f"{path}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ExportError(f"{path}: the output folder {parent} is not writable")


def _temp_name(path: Path, suffix: str) -> Path:
    # hidden, unique, and ends with the real suffix (usd-core picks the format by extension)
    return path.parent / f".{path.stem}.{uuid.uuid4().hex[:10]}.tmp{suffix}"


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike[str], *, overwrite: bool = False,
                suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; move it onto ``path`` when the block succeeds.

    On any exception the temporary file is removed and ``path`` is left untouched.

    Args:
        path: the final output file.
        overwrite: allow replacing an existing ``path``.
        suffix: suffix of the temporary file (defaults to ``path``'s own suffix).
    """
    dest = Path(path)
    check_destination(dest, overwrite)
    if dest.is_dir():
        raise ExportError(f"{dest}: is a folder, expected a file path")
    tmp = _temp_name(dest, dest.suffix if suffix is None else suffix)
    try:
        yield tmp
        if not tmp.exists():
            raise ExportError(f"{dest}: the writer produced no file")
        os.replace(tmp, dest)
    except PermissionError as exc:
        raise ExportError(f"{dest}: permission denied while writing ({exc})") from exc
    except OSError as exc:
        raise ExportError(f"{dest}: could not write ({exc})") from exc
    finally:
        with contextlib.suppress(OSError):
            if tmp.exists():
                tmp.unlink()


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike[str], *, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary folder next to ``path``; rename it to ``path`` when the block succeeds.

    An existing empty folder is replaced silently; a non-empty one needs ``overwrite`` (it
    is then removed only after the new folder is complete).
    """
    dest = Path(path)
    if dest.exists() and not dest.is_dir():
        raise ExportError(f"{dest}: exists and is not a folder")
    if dest.is_dir() and not any(dest.iterdir()):
        check_destination(dest, True)
    else:
        check_destination(dest, overwrite)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent))
    except OSError as exc:
        raise ExportError(f"{dest}: could not create a folder in {dest.parent} ({exc})") from exc
    old: Path | None = None
    try:
        yield tmp
        if dest.exists():
            old = dest.parent / f".{dest.name}.{uuid.uuid4().hex[:10]}.old"
            os.replace(dest, old)
        os.replace(tmp, dest)
        os.chmod(dest, 0o755)
    except PermissionError as exc:
        raise ExportError(f"{dest}: permission denied while writing ({exc})") from exc
    except OSError as exc:
        raise ExportError(f"{dest}: could not write ({exc})") from exc
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        if old is not None:
            if dest.exists():
                shutil.rmtree(old, ignore_errors=True)
            else:  # the rename into place failed: put the old output back
                with contextlib.suppress(OSError):
                    os.replace(old, dest)


def relative_reference(target: str | os.PathLike[str], output: Path) -> str:
    """``target`` relative to the folder of ``output`` when possible (portable references)."""
    t = Path(target).resolve()
    try:
        return Path(os.path.relpath(t, output.resolve().parent)).as_posix()
    except ValueError:  # different drive on Windows
        return t.as_posix()


@dataclass(frozen=True)
class AudioInput:
    """The audio that goes with an animation.

    Attributes:
        path: an existing audio file, or None.
        waveform: (N,) float32 mono samples in [-1, 1] (or (N, C)), or None.
        sample_rate: Hz of ``waveform`` (0 when there is none).
    """

    path: Path | None = None
    waveform: np.ndarray | None = None
    sample_rate: int = 0

    @property
    def present(self) -> bool:
        return self.path is not None or self.waveform is not None


def validate_audio(audio_path: str | os.PathLike[str] | None, audio: Any,
                   *, path: str | os.PathLike[str] = "<output>") -> AudioInput:
    """Check the optional audio file and / or ``(waveform, sample_rate)`` pair.

    Raises:
        ExportError: the audio file is missing, or the waveform is not finite / not 1-D or 2-D,
            or the sample rate is not a positive integer.
    """
    ap: Path | None = None
    if audio_path is not None and str(audio_path) != "":
        ap = Path(audio_path)
        if not ap.is_file():
            raise ExportError(f"{path}: audio file {ap} does not exist")
    wave: np.ndarray | None = None
    sr = 0
    if audio is not None:
        try:
            w, rate = audio
        except (TypeError, ValueError) as exc:
            raise ExportError(f"{path}: audio must be a (waveform, sample_rate) pair") from exc
        wave = np.asarray(w, dtype=np.float32)
        if wave.ndim not in (1, 2) or wave.shape[0] == 0:
            raise ExportError(f"{path}: audio waveform must have shape (N,) or (N, C) with N > 0, "
                              f"got {wave.shape}")
        if not np.isfinite(wave).all():
            raise ExportError(f"{path}: audio waveform contains NaN or inf")
        try:
            sr = int(rate)
        except (TypeError, ValueError) as exc:
            raise ExportError(f"{path}: audio sample rate must be an integer, got {rate!r}") from exc
        if sr <= 0 or sr != rate:
            raise ExportError(f"{path}: audio sample rate must be a positive integer, got {rate!r}")
    return AudioInput(ap, wave, sr)


def write_wav(path: Path, audio: AudioInput) -> None:
    """Write ``audio.waveform`` as a 16-bit PCM WAV file (clipped to [-1, 1])."""
    import soundfile as sf

    assert audio.waveform is not None
    sf.write(str(path), np.clip(audio.waveform, -1.0, 1.0), audio.sample_rate,
             subtype="PCM_16", format="WAV")
