"""Atomic file writes: write to a temporary file beside the destination, then ``os.replace``.

Readers only ever see a complete file (or the previous one); a failed or interrupted write
leaves no partial file behind; :func:`atomic_dir` does the same for a whole folder. Used by every
layer (stdlib and numpy only, so ``geometry`` may use it).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _default_mode() -> int:
    """The permission bits an ordinary ``open()`` would give (0o666 minus the umask)."""
    return 0o666 & ~_umask()


@contextmanager
def atomic_path(path: str | os.PathLike[str], *, suffix: str = ".tmp", fsync: bool = False) -> Iterator[Path]:
    """Yield a temporary path in ``path``'s folder; on success it replaces ``path``, on error it is removed.

    Args:
        path: the destination file (its folder must exist).
        suffix: the temporary file's suffix (libraries such as soundfile pick the format from it).
        fsync: flush the file to disk before the rename (checkpoints, trainer state).
    """
    dest = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=suffix, dir=dest.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, _default_mode())
        if fsync:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        os.replace(tmp, dest)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@contextmanager
def atomic_dir(path: str | os.PathLike[str], *, old: str | os.PathLike[str] | None = None) -> Iterator[Path]:
    """Yield a new temporary folder beside ``path``; on success it replaces ``path``, on error it is removed.

    A previous ``path`` is renamed to ``old`` (default: a hidden unique name) just before the new
    folder is moved in, and deleted afterwards; if that second rename fails it is put back. Readers
    that may run during a crash between the two renames can fall back to a fixed ``old`` name.

    Args:
        path: the destination folder (its parent must exist).
        old: where the previous folder waits during the swap; an existing folder there is removed.
    """
    dest = Path(path)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent))
    aside: Path | None = None
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())
        if dest.exists():
            aside = Path(old) if old is not None else dest.parent / f".{dest.name}.{uuid.uuid4().hex[:10]}.old"
            if aside.exists():
                shutil.rmtree(aside)
            os.replace(dest, aside)
        os.replace(tmp, dest)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        if aside is not None:
            if dest.exists():
                shutil.rmtree(aside, ignore_errors=True)
            else:  # the rename into place failed: put the previous folder back
                with contextlib.suppress(OSError):
                    os.replace(aside, dest)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes, *, fsync: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path, fsync=fsync) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str, *, fsync: bool = False) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically (newlines as given)."""
    with atomic_path(path, fsync=fsync) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
    return Path(path)


def atomic_save_npy(path: str | os.PathLike[str], array: np.ndarray) -> Path:
    """``np.save`` (no pickle) to ``path`` atomically."""
    with atomic_path(path, suffix=".npy") as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, np.asarray(array), allow_pickle=False)
    return Path(path)
