"""OBJ / PLY mesh sequences: one mesh file per frame.

Two ways to name the frames:

* a **folder** (``out/frames/`` with ``format="obj"`` or ``"ply"``): the folder is created
  atomically and holds ``frame_0000.obj``, ``frame_0001.obj``, ... plus ``sequence.json``
  (fps, frame count, file pattern, audio reference) and ``audio.wav`` when a waveform is given;
* a **pattern** with one printf integer field (``out/frame_%04d.ply``): the frames go into
  the pattern's (existing) folder; they are written to a temporary folder first and moved
  into place only when every frame is complete.

Files are formatted in bulk with numpy (the face block is formatted once and reused); PLY is
``binary_little_endian`` by default (``ascii=True`` for text), OBJ is text with ``precision``
significant digits (9 = exact float32 round trip).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from scantalk.animation import Animation
from scantalk.errors import ExportError
from scantalk.export._common import (
    ExportResult,
    atomic_folder,
    check_destination,
    relative_reference,
    write_wav,
)

PATTERN_RE = re.compile(r"%(0?\d*)d")
DEFAULT_STEM = "frame_"


def is_pattern(path: str | os.PathLike[str]) -> bool:
    """True when the file name holds a printf integer field such as ``%04d``."""
    return bool(PATTERN_RE.search(Path(path).name))


def _check_pattern(path: Path) -> str:
    name = path.name
    fields = PATTERN_RE.findall(name)
    if len(fields) != 1 or name.count("%") != 1:
        raise ExportError(f"{path}: a frame pattern needs exactly one integer field like %04d")
    return name


def _float_block(v: np.ndarray, prefix: str, precision: int) -> str:
    """``prefix x y z\\n`` per row, formatted by one C-level %-operation."""
    row = f"{prefix}%.{precision}g %.{precision}g %.{precision}g\n"
    return (row * v.shape[0]) % tuple(v.ravel().tolist())


def _int_block(f: np.ndarray, row: str) -> str:
    return (row * f.shape[0]) % tuple(f.ravel().tolist())


class _ObjFormatter:
    def __init__(self, faces: np.ndarray | None, precision: int) -> None:
        self.precision = precision
        self.face_block = "" if faces is None else _int_block(faces + 1, "f %d %d %d\n")

    def frame(self, v: np.ndarray) -> bytes:
        text = ("# scantalk animation frame\n" + _float_block(v, "v ", self.precision)
                + self.face_block)
        return text.encode("ascii")


class _PlyFormatter:
    def __init__(self, faces: np.ndarray | None, num_vertices: int, ascii: bool,
                 precision: int) -> None:
        self.ascii = ascii
        self.precision = precision
        nf = 0 if faces is None else faces.shape[0]
        fmt = "ascii" if ascii else "binary_little_endian"
        header = (f"ply\nformat {fmt} 1.0\ncomment scantalk animation frame\n"
                  f"element vertex {num_vertices}\nproperty float x\nproperty float y\n"
                  f"property float z\n")
        if nf:
            header += f"element face {nf}\nproperty list uchar int vertex_indices\n"
        self.header = (header + "end_header\n").encode("ascii")
        if faces is None:
            self.face_block = b""
        elif ascii:
            self.face_block = _int_block(faces, "3 %d %d %d\n").encode("ascii")
        else:
            rec = np.zeros(nf, dtype=[("n", "u1"), ("i", "<i4", (3,))])
            rec["n"] = 3
            rec["i"] = faces
            self.face_block = rec.tobytes()

    def frame(self, v: np.ndarray) -> bytes:
        if self.ascii:
            body = _float_block(v, "", self.precision).encode("ascii")
        else:
            body = v.astype("<f4", copy=False).tobytes()
        return self.header + body + self.face_block


def write_mesh_sequence(
    path: str | os.PathLike[str],
    anim: Animation,
    *,
    format: str | None = None,
    overwrite: bool = False,
    ascii: bool = False,
    precision: int = 9,
    start_number: int = 0,
) -> ExportResult:
    """Write one OBJ or PLY file per frame.

    Args:
        path: a folder (then ``format`` is required) or a pattern such as ``frame_%04d.ply``.
        anim: the animation (vertices (T, V, 3) in the caller's units, faces, fps, audio).
        format: ``"obj"`` or ``"ply"`` (default: the pattern's extension).
        overwrite: replace an existing non-empty folder or existing frame files.
        ascii: PLY as text instead of binary little-endian.
        precision: significant digits of text coordinates.
        start_number: number of the first frame in file names.
    """
    dest = Path(path)
    pattern = is_pattern(dest)
    fmt = (format or (dest.suffix.lstrip(".") if pattern else "")).lower()
    if fmt not in ("obj", "ply"):
        raise ExportError(f"{dest}: a mesh sequence needs format 'obj' or 'ply' "
                          f"(got {format or dest.suffix or 'none'!r})")
    if pattern and dest.suffix.lower() != f".{fmt}":
        raise ExportError(f"{dest}: the pattern's extension does not match format {fmt!r}")
    if not 1 <= int(precision) <= 17:
        raise ExportError(f"{dest}: precision must be within 1..17 significant digits")
    if int(start_number) < 0:
        raise ExportError(f"{dest}: start_number must be >= 0")
    anim = anim.validated(dest)
    formatter: _ObjFormatter | _PlyFormatter
    if fmt == "obj":
        formatter = _ObjFormatter(anim.faces, int(precision))
    else:
        formatter = _PlyFormatter(anim.faces, anim.num_vertices, bool(ascii), int(precision))

    name_pattern = _check_pattern(dest) if pattern else f"{DEFAULT_STEM}%04d.{fmt}"
    names = [name_pattern % (i + int(start_number)) for i in range(anim.num_frames)]
    if len(set(names)) != len(names):
        raise ExportError(f"{dest}: the pattern gives several frames the same file name")
    notes = ["mesh files cannot hold audio"] if anim.has_audio else []

    if not pattern:
        with atomic_folder(dest, overwrite=overwrite) as tmp:
            for name, v in zip(names, anim.vertices):
                (tmp / name).write_bytes(formatter.frame(v))
            audio_ref = relative_reference(anim.audio_path, dest / "x") if anim.audio_path else None
            if not anim.audio_path and anim.audio is not None:
                write_wav(tmp / "audio.wav", anim)
                audio_ref = "audio.wav"
                notes = ["audio written to the folder as audio.wav"]
            meta = {"format": "scantalk-mesh-sequence", "version": 1, "fps": anim.fps,
                    "frames": anim.num_frames, "vertices": anim.num_vertices,
                    "faces": 0 if anim.faces is None else int(anim.faces.shape[0]),
                    "pattern": name_pattern, "start_number": int(start_number),
                    "audio": audio_ref}
            (tmp / "sequence.json").write_text(json.dumps(meta, indent=2) + "\n")
        files = [dest / n for n in names]
        return ExportResult(dest, fmt, files, notes=notes)

    folder = dest.parent if str(dest.parent) else Path(".")
    targets = [folder / n for n in names]
    check_destination(targets[0], overwrite)
    if not overwrite:
        existing = [t for t in targets if t.exists()]
        if existing:
            raise ExportError(f"{existing[0]}: already exists ({len(existing)} frame file(s) of "
                              f"{dest.name}); pass overwrite=True (--overwrite) to replace them")
    staging = folder / f".{names[0]}.frames.tmp"
    with atomic_folder(staging, overwrite=True) as tmp:
        for name, v in zip(names, anim.vertices):
            (tmp / name).write_bytes(formatter.frame(v))
    try:
        for name, target in zip(names, targets):
            os.replace(staging / name, target)
    except OSError as exc:
        raise ExportError(f"{dest}: could not move frames into place ({exc})") from exc
    finally:
        import shutil

        shutil.rmtree(staging, ignore_errors=True)
    return ExportResult(dest, fmt, targets, notes=notes)
