"""Exporters: npz, OBJ/PLY sequences, PC2, MDD, glTF/GLB, USD, MP4 video.

One entry point, :func:`write_animation`, picks the format from ``format=`` or the output's
extension (see :data:`FORMATS`); each format family lives in its own module:

=========  ===========================  =====================================================
format     output                       module
=========  ===========================  =====================================================
npz        ``anim.npz``                 :mod:`scantalk.export.npz` (the contract format)
obj, ply   ``frames/`` or ``f_%04d.ply`` :mod:`scantalk.export.mesh_sequence`
pc2, mdd   ``anim.pc2`` / ``anim.mdd``  :mod:`scantalk.export.pointcache` (+ readers)
gltf, glb  ``anim.gltf`` / ``anim.glb`` :mod:`scantalk.export.gltf` (PCA morph targets)
usd        ``.usd`` ``.usda`` ``.usdc`` :mod:`scantalk.export.usd` (time-sampled points)
mp4        ``anim.mp4``                 :mod:`scantalk.export.video` (CPU render + ffmpeg)
=========  ===========================  =====================================================

Every writer takes the one record, :class:`scantalk.animation.Animation` (``write_x(path, anim,
**opts)``), checks it once (:meth:`~scantalk.animation.Animation.validated`), refuses to replace an existing output unless
``overwrite=True``, and writes atomically (temporary file / folder + rename).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from scantalk.animation import Animation
from scantalk.errors import ExportError
from scantalk.export._common import ExportResult
from scantalk.export.gltf import read_gltf_animation
from scantalk.export.mesh_sequence import is_pattern
from scantalk.export.npz import read_npz
from scantalk.export.pointcache import read_mdd, read_pc2
from scantalk.export.usd import read_usd

__all__ = ["Animation", "FORMATS", "ExportFormat", "ExportResult", "detect_format", "write_animation",
           "supported_formats", "read_npz", "read_pc2", "read_mdd", "read_gltf_animation",
           "read_usd"]


@dataclass(frozen=True)
class ExportFormat:
    """One registered export format.

    Attributes:
        name: the ``format=`` name.
        extensions: file suffixes that select it (lower case, with the dot).
        description: one line for ``--help`` and error messages.
        sequence: True for one-file-per-frame outputs (folder or ``%04d`` pattern).
        writer_path: ``module:function`` of the writer (imported lazily; heavy dependencies
            such as usd-core load only when used).
        fixed_options: keyword arguments always passed to the writer.
    """

    name: str
    extensions: tuple[str, ...]
    description: str
    sequence: bool
    writer_path: str
    fixed_options: tuple[tuple[str, Any], ...] = ()

    @property
    def writer(self) -> Callable[..., ExportResult]:
        import importlib

        module, func = self.writer_path.split(":")
        return getattr(importlib.import_module(module), func)


FORMATS: dict[str, ExportFormat] = {
    f.name: f
    for f in (
        ExportFormat("npz", (".npz",), "NumPy archive: vertices, faces, fps, audio_path", False,
                     "scantalk.export.npz:write_npz"),
        ExportFormat("obj", (".obj",), "OBJ per frame (folder + format='obj', or frame_%04d.obj)",
                     True, "scantalk.export.mesh_sequence:write_mesh_sequence",
                     (("format", "obj"),)),
        ExportFormat("ply", (".ply",), "PLY per frame (folder + format='ply', or frame_%04d.ply)",
                     True, "scantalk.export.mesh_sequence:write_mesh_sequence",
                     (("format", "ply"),)),
        ExportFormat("pc2", (".pc2",), "PC2 point cache (3ds Max, Blender, Maya)", False,
                     "scantalk.export.pointcache:write_pc2"),
        ExportFormat("mdd", (".mdd",), "MDD point cache (LightWave, Blender)", False,
                     "scantalk.export.pointcache:write_mdd"),
        ExportFormat("gltf", (".gltf",), "glTF 2.0 JSON with PCA morph-target animation", False,
                     "scantalk.export.gltf:write_gltf", (("binary", False),)),
        ExportFormat("glb", (".glb",), "binary glTF 2.0 with PCA morph-target animation", False,
                     "scantalk.export.gltf:write_gltf", (("binary", True),)),
        ExportFormat("usd", (".usd", ".usda", ".usdc"), "USD stage with time-sampled points",
                     False, "scantalk.export.usd:write_usd"),
        ExportFormat("mp4", (".mp4",), "H.264 video with AAC audio, rendered on the CPU", False,
                     "scantalk.export.video:write_video"),
    )
}

_ALIASES = {"usda": "usd", "usdc": "usd", "video": "mp4", "pointcache2": "pc2"}
_NO_AUDIO = {"pc2", "mdd"}


def supported_formats() -> str:
    """A one-line list of the format names and extensions, for messages."""
    return ", ".join(f"{f.name} ({'/'.join(f.extensions)})" for f in FORMATS.values()) + \
        "; obj/ply sequences go to a folder or a name with %04d"


def detect_format(path: str | os.PathLike[str], format: str | None = None) -> ExportFormat:
    """The export format for ``path``: ``format`` if given, else from the extension.

    Raises:
        ExportError: unknown format or extension (lists the supported ones), or a mesh-sequence
            extension on a single file name (needs a folder or a ``%04d`` pattern).
    """
    p = Path(path)
    raw = str(path)
    if format is not None:
        key = _ALIASES.get(format.lower().lstrip("."), format.lower().lstrip("."))
        if key not in FORMATS:
            raise ExportError(f"{p}: unknown export format {format!r}; supported: "
                              f"{supported_formats()}")
        fmt = FORMATS[key]
        if not fmt.sequence and p.suffix.lower() not in fmt.extensions:
            raise ExportError(f"{p}: format {fmt.name!r} needs a file ending with "
                              f"{' or '.join(fmt.extensions)}")
        return fmt
    folderish = raw.endswith(("/", os.sep)) or p.is_dir() or p.suffix == ""
    suffix = p.suffix.lower()
    if folderish and not is_pattern(p):
        raise ExportError(f"{p}: a folder output needs format='obj' or 'ply' (--format); "
                          f"or give a file with one of: {supported_formats()}")
    for fmt in FORMATS.values():
        if suffix in fmt.extensions:
            if fmt.sequence and not is_pattern(p):
                raise ExportError(
                    f"{p}: {fmt.name.upper()} holds one frame; write the animation to a folder "
                    f"with format={fmt.name!r} or to a pattern such as "
                    f"{p.with_name(p.stem + '_%04d' + p.suffix)}")
            return fmt
    raise ExportError(f"{p}: unknown export extension {p.suffix!r}; supported: "
                      f"{supported_formats()}")


def write_animation(
    path: str | os.PathLike[str],
    anim: Animation,
    *,
    format: str | None = None,
    overwrite: bool = False,
    **opts: Any,
) -> ExportResult:
    """Write an animation in the format chosen by ``format`` or the extension of ``path``.

    Args:
        path: output file, folder (obj/ply sequences) or ``%04d`` pattern.
        anim: the animation: (T, V, 3) vertices in the caller's frame and units, faces (None for
            a point cloud: npz, pc2, mdd, ply, usd, gltf only), fps, and the audio that goes with
            it: ``anim.audio_path`` (npz: stored path; glTF: URI in extras; USD: SpatialAudio
            prim; mp4: muxed; PC2/MDD/OBJ/PLY: not storable) or ``anim.audio`` at
            ``anim.sample_rate`` Hz, used where no file is given (mp4: muxed; npz: stored;
            glTF/USD: written next to the output as ``<stem>.wav``). Checked once here
            (:meth:`Animation.validated`).
        format: one of :data:`FORMATS` (or ``usda``/``usdc``/``video``); default from the path.
        overwrite: replace an existing output (otherwise ExportError suggesting --overwrite).
        **opts: format-specific options (see each writer), e.g. ``max_error`` / ``max_targets``
            (glTF), ``size`` / ``side_view`` / ``progress`` (mp4), ``meters_per_unit`` (USD),
            ``ascii`` / ``precision`` (OBJ/PLY).

    Returns:
        :class:`ExportResult` (path-like) with the files written and format notes.

    Raises:
        ExportError: unsupported format, bad input, existing or unwritable output.
    """
    if not isinstance(anim, Animation):
        raise ExportError(f"{path}: write_animation takes a scantalk.animation.Animation "
                          f"(build one with Animation.checked(vertices, faces, fps)), got {type(anim).__name__}")
    fmt = detect_format(path, format)
    anim = anim.validated(path, require_faces=fmt.name == "mp4")
    kwargs: dict[str, Any] = dict(fmt.fixed_options)
    kwargs.update(opts)
    kwargs["overwrite"] = overwrite
    notes: list[str] = []
    if fmt.name in _NO_AUDIO and anim.has_audio:
        notes.append(f"{fmt.name.upper()} cannot hold audio; the audio was not exported")
    try:
        result = fmt.writer(path, anim, **kwargs)
    except TypeError as exc:
        if "unexpected keyword" in str(exc):
            raise ExportError(f"{path}: {exc} (format {fmt.name!r})") from exc
        raise
    result.notes = notes + result.notes
    return result
