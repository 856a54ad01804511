"""What the exporters share beyond :mod:`scantalk.atomic`: the result record, the overwrite refusal,
file / folder writes with those rules, portable references and the WAV sidecar.

Every writer goes through :func:`atomic_file` or :func:`atomic_folder` (built on
:func:`scantalk.atomic.atomic_path` / :func:`~scantalk.atomic.atomic_dir`), so a failed or
interrupted export never leaves a half-written file under the requested name. Input validation is
:meth:`scantalk.animation.Animation.checked`.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import soundfile as sf

from scantalk.animation import Animation
from scantalk.atomic import atomic_dir, atomic_path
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


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike[str], *, overwrite: bool = False,
                suffix: str | None = None) -> Iterator[Path]:
    """:func:`scantalk.atomic.atomic_path` with the exporters' rules: refuse an existing output
    unless ``overwrite``, and turn OS errors into an :class:`ExportError` naming ``path``.

    Args:
        path: the final output file.
        overwrite: allow replacing an existing ``path``.
        suffix: suffix of the temporary file (defaults to ``path``'s own suffix; usd-core picks
            the format from it).
    """
    dest = Path(path)
    check_destination(dest, overwrite)
    if dest.is_dir():
        raise ExportError(f"{dest}: is a folder, expected a file path")
    try:
        with atomic_path(dest, suffix=dest.suffix if suffix is None else suffix) as tmp:
            tmp.unlink()  # writers create the file themselves (some refuse an existing one)
            yield tmp
            if not tmp.exists():
                raise ExportError(f"{dest}: the writer produced no file")
    except PermissionError as exc:
        raise ExportError(f"{dest}: permission denied while writing ({exc})") from exc
    except OSError as exc:
        raise ExportError(f"{dest}: could not write ({exc})") from exc


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike[str], *, overwrite: bool = False) -> Iterator[Path]:
    """:func:`scantalk.atomic.atomic_dir` with the exporters' rules.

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
        with atomic_dir(dest) as tmp:
            yield tmp
    except PermissionError as exc:
        raise ExportError(f"{dest}: permission denied while writing ({exc})") from exc
    except OSError as exc:
        raise ExportError(f"{dest}: could not write ({exc})") from exc


def relative_reference(target: str | os.PathLike[str], output: Path) -> str:
    """``target`` relative to the folder of ``output`` when possible (portable references)."""
    t = Path(target).resolve()
    try:
        return Path(os.path.relpath(t, output.resolve().parent)).as_posix()
    except ValueError:  # different drive on Windows
        return t.as_posix()


def write_wav(path: Path, anim: Animation) -> None:
    """Write ``anim.audio`` as a 16-bit PCM WAV file at ``anim.sample_rate`` Hz (clipped to [-1, 1])."""
    assert anim.audio is not None
    sf.write(str(path), np.clip(anim.audio, -1.0, 1.0), anim.sample_rate, subtype="PCM_16", format="WAV")
