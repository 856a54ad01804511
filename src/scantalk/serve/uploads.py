"""Uploaded inputs: server-side names, the mesh/audio checks, and messages that name the client's file.

The server never builds a path from a request: an upload is stored as ``mesh<ext>`` or
``audio<ext>`` in the job's folder, where ``<ext>`` is one of a fixed list. The client's file
name is kept only as a label for messages (the CLI's message with that label in place of the
server path).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from scantalk.constants import SAMPLE_RATE
from scantalk.data.audio import load_audio
from scantalk.errors import AudioError, ConfigError, ExportError, MeshError, ScanTalkError
from scantalk.export.gltf import read_gltf_animation
from scantalk.geometry.align import axis_vector, rotation_from_up_forward
from scantalk.geometry.io import read_mesh
from scantalk.geometry.mesh import Mesh
from scantalk.serve.settings import AUDIO_EXTENSIONS, MESH_EXTENSIONS, RESULT_FORMATS

_UNSAFE = re.compile(r"[^A-Za-z0-9._ ()+\-]")


def display_name(filename: str | None, fallback: str) -> str:
    """A short printable label for a client's file name (its last component only)."""
    if not filename:
        return fallback
    base = re.split(r"[\\/]", filename)[-1].strip()
    base = _UNSAFE.sub("_", base)[:80]
    return base or fallback


def upload_extension(filename: str | None, allowed: tuple[str, ...], what: str, label: str) -> str:
    """The lower-case extension of ``filename`` if it is one of ``allowed``, else a one-line error."""
    ext = Path(display_name(filename, "")).suffix.lower()
    if ext not in allowed:
        err = MeshError if what == "mesh" else AudioError
        raise err(f"{label}: unknown {what} file extension {ext or '(none)'!r}; supported: "
                  f"{', '.join(allowed)}")
    return ext


def mesh_extension(filename: str | None, label: str) -> str:
    return upload_extension(filename, MESH_EXTENSIONS, "mesh", label)


def audio_extension(filename: str | None, label: str) -> str:
    return upload_extension(filename, AUDIO_EXTENSIONS, "audio", label)


def relabel(message: str, labels: dict[str, str], *, one_line: bool = True) -> str:
    """``message`` with each server path replaced by the client's label (on one line by default)."""
    for path, label in sorted(labels.items(), key=lambda kv: -len(kv[0])):
        message = message.replace(path, label)
    return " ".join(message.split()) if one_line else message


def read_input_mesh(path: Path) -> Mesh:
    """Read an uploaded mesh: OBJ/PLY/OFF/STL through :func:`read_mesh`, GLB through the glTF reader.

    A GLB contributes the rest pose of its first mesh (positions and triangles).
    """
    if path.suffix.lower() != ".glb":
        return read_mesh(path)
    try:
        vertices, faces, _ = read_gltf_animation(path)
    except ExportError as exc:
        raise MeshError(str(exc)) from None
    except (ValueError, IndexError, KeyError, TypeError, OverflowError) as exc:
        raise MeshError(f"{path}: cannot parse GLB data ({type(exc).__name__}: {exc})") from None
    verts = np.asarray(vertices[0], dtype=np.float64)
    if verts.shape[0] < 3 or not np.isfinite(verts).all():
        raise MeshError(f"{path}: the GLB mesh has fewer than 3 finite vertices")
    if faces is not None and faces.size and (faces.min() < 0 or faces.max() >= verts.shape[0]):
        raise MeshError(f"{path}: a face index is out of range")
    return Mesh(verts, faces, source=path)


def check_mesh_size(mesh: Mesh, label: str, max_vertices: int) -> None:
    """Refuse a mesh above ``max_vertices`` before it is queued."""
    if mesh.num_vertices > max_vertices:
        raise MeshError(f"{label}: {mesh.num_vertices} vertices is above --max-vertices {max_vertices}; "
                        "decimate the mesh, or start the server with a larger --max-vertices")


def check_audio(path: Path, label: str, max_audio_s: float) -> float:
    """Decode an uploaded audio file (the CLI's checks) and return its duration in seconds."""
    try:
        wave = load_audio(path)
    except AudioError as exc:
        raise AudioError(relabel(str(exc), {str(path): label})) from None
    seconds = wave.shape[0] / SAMPLE_RATE
    check_duration(seconds, label, max_audio_s)
    return seconds


def check_duration(seconds: float, label: str, max_audio_s: float) -> None:
    if seconds > max_audio_s:
        raise AudioError(f"{label}: {seconds:.1f} s of speech is above the server's limit of "
                         f"{max_audio_s:g} s (--max-audio-seconds)")


def parse_options(fps: Any, units: Any, up: Any, forward: Any, formats: Any,
                  text: Any, max_text_chars: int) -> dict[str, Any]:
    """Validate the job options as the CLI would; returns the worker's option dict."""
    try:
        fps_value = float(fps)
    except (TypeError, ValueError):
        raise ConfigError(f"fps must be a number, got {str(fps)[:40]!r}") from None
    if not np.isfinite(fps_value) or fps_value <= 0:
        raise ConfigError(f"fps must be a positive number, got {fps_value}")
    if fps_value > 240:
        raise ConfigError(f"fps must be at most 240, got {fps_value:g}")
    if units not in (None, "", "m", "cm", "mm"):
        raise ConfigError(f"units must be one of m, cm, mm, got {str(units)[:40]!r}")
    up = up or None
    forward = forward or None
    try:
        rotation_from_up_forward(axis_vector(up or "+y"), axis_vector(forward or "+z"))
    except MeshError as exc:
        raise ConfigError(str(exc)) from None
    names = [f.strip().lower() for f in str(formats or "npz,glb").split(",") if f.strip()]
    for name in names:
        if name not in RESULT_FORMATS:
            raise ConfigError(f"unknown result format {name[:40]!r}; supported: {', '.join(RESULT_FORMATS)}")
    if not names:
        raise ConfigError(f"no result format; supported: {', '.join(RESULT_FORMATS)}")
    if text is not None:
        if not str(text).strip():
            raise ConfigError("text is empty: give the words to synthesise")
        if len(str(text)) > max_text_chars:
            raise ConfigError(f"text is {len(str(text))} characters, above the server's limit of {max_text_chars}")
    if "npz" not in names:
        names.insert(0, "npz")  # the record other formats are exported from on demand
    if "glb" not in names:
        names.append("glb")  # what the studio plays
    return {"fps": fps_value, "units": units or None, "up": up, "forward": forward,
            "formats": list(dict.fromkeys(names))}


def error_body(exc: ScanTalkError, labels: dict[str, str] | None = None) -> dict[str, str]:
    """The JSON body of a refused request: the one-line message and the error's class."""
    return {"error": relabel(str(exc), labels or {}), "kind": type(exc).__name__}
