"""Point caches: PC2 (3ds Max / Blender / Maya, little-endian) and MDD (LightWave / Blender, big-endian).

PC2 layout (little-endian)::

    char[12]  b"POINTCACHE2\\0"
    int32     version = 1
    int32     numPoints
    float32   startFrame
    float32   sampleRate        (frames between two samples; 1.0 = one sample per frame)
    int32     numSamples
    float32   x, y, z per point per sample   (numSamples * numPoints * 3 values)

MDD layout (big-endian)::

    int32     numFrames
    int32     numPoints
    float32   time in seconds, one per frame
    float32   x, y, z per point per frame

Neither format stores faces or audio; PC2 does not store the frame rate (MDD does, through
its per-frame times). Positions are written as-is (no axis or unit conversion).
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scantalk.animation import Animation
from scantalk.errors import ExportError
from scantalk.export._common import ExportResult, atomic_file

PC2_MAGIC = b"POINTCACHE2\0"
PC2_HEADER = struct.Struct("<12siiffi")  # 32 bytes
MDD_HEADER = struct.Struct(">ii")  # 8 bytes


def write_pc2(
    path: str | os.PathLike[str],
    anim: Animation,
    *,
    overwrite: bool = False,
    start_frame: float = 0.0,
    sample_rate: float = 1.0,
) -> ExportResult:
    """Write a PC2 point cache.

    Args:
        path: output ``.pc2`` file.
        anim: the animation (vertices (T, V, 3) in the caller's units, faces, fps, audio).
        overwrite: replace an existing file.
        start_frame: the header's startFrame.
        sample_rate: the header's sampleRate, in frames between samples (1.0 = every frame).
    """
    dest = Path(path)
    anim = anim.validated(dest)
    if not (np.isfinite(start_frame) and np.isfinite(sample_rate) and sample_rate > 0):
        raise ExportError(f"{dest}: start_frame must be finite and sample_rate > 0")
    header = PC2_HEADER.pack(PC2_MAGIC, 1, anim.num_vertices, float(start_frame),
                             float(sample_rate), anim.num_frames)
    with atomic_file(dest, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(header)
            fh.write(anim.vertices.astype("<f4", copy=False).tobytes(order="C"))
    return ExportResult(dest, "pc2", [dest],
                        notes=["PC2 stores points only (no faces, fps or audio)"])


def write_mdd(
    path: str | os.PathLike[str],
    anim: Animation,
    *,
    overwrite: bool = False,
    start_time: float = 0.0,
) -> ExportResult:
    """Write an MDD point cache; frame ``t`` gets the time ``start_time + t / fps`` seconds.

    Args:
        path: output ``.mdd`` file.
        anim: the animation (vertices (T, V, 3) in the caller's units, faces, fps, audio).
        overwrite: replace an existing file.
        start_time: time of the first frame, in seconds.
    """
    dest = Path(path)
    anim = anim.validated(dest)
    times = (float(start_time) + np.arange(anim.num_frames, dtype=np.float64) / anim.fps)
    with atomic_file(dest, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(MDD_HEADER.pack(anim.num_frames, anim.num_vertices))
            fh.write(times.astype(">f4").tobytes())
            fh.write(anim.vertices.astype(">f4").tobytes(order="C"))
    return ExportResult(dest, "mdd", [dest],
                        notes=["MDD stores points and frame times only (no faces or audio)"])


@dataclass(frozen=True)
class PointCache:
    """A point cache read from disk.

    Attributes:
        vertices: (T, V, 3) float32 positions.
        times: (T,) float64 sample times: seconds for MDD; frame numbers for PC2
            (startFrame + i * sampleRate).
        start_frame: PC2 startFrame (0.0 for MDD).
        sample_rate: PC2 sampleRate (frames between samples; 0.0 for MDD).
        fps: frames per second implied by MDD times (None for PC2 or a single frame).
    """

    vertices: np.ndarray
    times: np.ndarray
    start_frame: float = 0.0
    sample_rate: float = 0.0
    fps: float | None = None


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError as exc:
        raise ExportError(f"{path}: no such file") from exc
    except OSError as exc:
        raise ExportError(f"{path}: cannot read ({exc})") from exc


def read_pc2(path: str | os.PathLike[str]) -> PointCache:
    """Read a PC2 file (header checked, body size checked against the header).

    Raises:
        ExportError: bad magic or version, negative counts, or a truncated / oversized body.
    """
    p = Path(path)
    data = _read_bytes(p)
    if len(data) < PC2_HEADER.size:
        raise ExportError(f"{p}: too short for a PC2 header ({len(data)} bytes)")
    magic, version, npts, start, rate, nsamp = PC2_HEADER.unpack_from(data, 0)
    if magic != PC2_MAGIC:
        raise ExportError(f"{p}: not a PC2 file (magic {magic!r})")
    if version != 1:
        raise ExportError(f"{p}: unsupported PC2 version {version}")
    if npts < 0 or nsamp < 0:
        raise ExportError(f"{p}: corrupt PC2 header (numPoints={npts}, numSamples={nsamp})")
    expected = PC2_HEADER.size + 12 * npts * nsamp
    if len(data) != expected:
        raise ExportError(f"{p}: PC2 body has {len(data) - PC2_HEADER.size} bytes, header says "
                          f"{12 * npts * nsamp} ({nsamp} samples x {npts} points): truncated or corrupt")
    v = np.frombuffer(data, dtype="<f4", offset=PC2_HEADER.size).reshape(nsamp, npts, 3)
    times = start + rate * np.arange(nsamp, dtype=np.float64)
    return PointCache(v.astype(np.float32), times, float(start), float(rate), None)


def read_mdd(path: str | os.PathLike[str]) -> PointCache:
    """Read an MDD file (sizes checked against the header).

    Raises:
        ExportError: negative counts or a truncated / oversized file.
    """
    p = Path(path)
    data = _read_bytes(p)
    if len(data) < MDD_HEADER.size:
        raise ExportError(f"{p}: too short for an MDD header ({len(data)} bytes)")
    nframes, npts = MDD_HEADER.unpack_from(data, 0)
    if nframes < 0 or npts < 0:
        raise ExportError(f"{p}: corrupt MDD header (numFrames={nframes}, numPoints={npts})")
    expected = MDD_HEADER.size + 4 * nframes + 12 * nframes * npts
    if len(data) != expected:
        raise ExportError(f"{p}: MDD file has {len(data)} bytes, header ({nframes} frames x "
                          f"{npts} points) implies {expected}: truncated or corrupt")
    times = np.frombuffer(data, dtype=">f4", count=nframes, offset=MDD_HEADER.size)
    v = np.frombuffer(data, dtype=">f4", offset=MDD_HEADER.size + 4 * nframes)
    v = v.reshape(nframes, npts, 3).astype(np.float32)
    fps = None
    if nframes > 1:
        dt = float(np.median(np.diff(times.astype(np.float64))))
        fps = 1.0 / dt if dt > 0 else None
    return PointCache(v, times.astype(np.float64), 0.0, 0.0, fps)
