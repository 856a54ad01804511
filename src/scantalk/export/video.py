"""MP4 video export: frames rendered headless on the CPU (:mod:`scantalk.export.render`),
piped as raw RGB to the ffmpeg binary shipped by ``imageio-ffmpeg`` (no display, no system
ffmpeg), H.264 (libx264, yuv420p) with the audio muxed as AAC.

The audio is padded with silence (``apad``) and the output cut at ``-t T/fps``, so the video
always lasts T / fps seconds whatever the audio length.
"""

from __future__ import annotations

import logging
import os
import subprocess
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from fractions import Fraction
from pathlib import Path

import numpy as np

from scantalk.animation import Animation
from scantalk.errors import ExportError
from scantalk.export._common import (
    ExportResult,
    atomic_file,
    check_destination,
    write_wav,
)
from scantalk.export.render import Renderer

log = logging.getLogger(__name__)


def ffmpeg_executable() -> str:
    """Path of the ffmpeg binary bundled with ``imageio-ffmpeg``.

    Raises:
        ExportError: imageio-ffmpeg is not installed or has no binary for this platform.
    """
    try:
        import imageio_ffmpeg
    except ImportError as exc:
        raise ExportError("MP4 export needs imageio-ffmpeg: pip install 'scantalk[export]'") from exc
    try:
        return str(imageio_ffmpeg.get_ffmpeg_exe())
    except RuntimeError as exc:
        raise ExportError(f"imageio-ffmpeg has no ffmpeg binary here ({exc})") from exc


def _rate(fps: float) -> str:
    frac = Fraction(fps).limit_denominator(1001)
    if abs(float(frac) - fps) > 1e-6 * fps:
        return f"{fps:.6f}"
    return f"{frac.numerator}/{frac.denominator}"


def _rendered(renderer: Renderer, vertices: np.ndarray, threads: int) -> Iterator[np.ndarray]:
    """Frames in order; with ``threads`` > 1 up to 2 x threads frames are rendered ahead."""
    if threads <= 1:
        for v in vertices:
            yield renderer.render(v)
        return
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="scantalk-render") as pool:
        pending: deque[Future[np.ndarray]] = deque()
        it = iter(vertices)
        try:
            for v in it:
                pending.append(pool.submit(renderer.render, v))
                if len(pending) >= 2 * threads:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            for fut in pending:
                fut.cancel()


def write_video(
    path: str | os.PathLike[str],
    anim: Animation,
    *,
    overwrite: bool = False,
    size: tuple[int, int] | int = 512,
    side_view: bool = False,
    forward: tuple[float, float, float] = (0.0, 0.0, 1.0),
    up: tuple[float, float, float] = (0.0, 1.0, 0.0),
    focus: tuple[tuple[float, float, float], float] | None = None,
    shading: str = "phong",
    crf: int = 18,
    preset: str = "veryfast",
    audio_bitrate: str = "160k",
    progress: Callable[[int, int], None] | None = None,
    threads: int | None = None,
) -> ExportResult:
    """Render the animation and write an MP4 (H.264 + AAC).

    Args:
        path: output ``.mp4``.
        anim: the animation (vertices (T, V, 3) in the caller's units, faces, fps, audio).
        overwrite: replace an existing file.
        size: (width, height) per view in pixels, or one int for a square (made even).
        side_view: add a profile view to the right of the front view.
        forward, up: the face's looking and up directions in the vertices' frame (defaults:
            +z and +y, the FLAME / VOCA frame); the camera is fixed from frame 0's bounding box.
        focus: ``(centre, radius)`` of the face in the vertices' frame: the camera frames the
            vertices within that sphere instead of the whole bounding box (a bust's shoulders).
        shading: ``"phong"`` or ``"gouraud"``.
        crf, preset: libx264 quality and speed.
        audio_bitrate: AAC bit rate.
        progress: called as ``progress(frames_done, total)`` after each frame.
        threads: frames rendered concurrently (numpy releases the GIL in its kernels);
            default 1 on <= 2 cores, else ``min(4, cores - 1)`` (a core is left to ffmpeg).

    Returns:
        ExportResult; ``info`` holds ``ms_per_frame_render`` (wall time until the last frame
        was handed to ffmpeg, per frame), ``ms_per_frame_total`` (including the final encode),
        ``width``, ``height``, ``views``, ``threads``.
    """
    dest = Path(path)
    anim = anim.validated(dest, require_faces=True)
    check_destination(dest, overwrite)
    wh = (int(size), int(size)) if isinstance(size, (int, np.integer)) else (int(size[0]),
                                                                               int(size[1]))
    assert anim.faces is not None
    renderer = Renderer(anim.faces, anim.vertices[0], size=wh, side_view=side_view,
                        forward=tuple(forward), up=tuple(up), shading=shading, focus=focus)
    height, width, _ = renderer.frame_shape
    cpus = os.cpu_count() or 1
    n_threads = int(threads) if threads is not None else (1 if cpus <= 2 else min(4, cpus - 1))
    if n_threads < 1:
        raise ExportError(f"{dest}: threads must be >= 1, got {threads!r}")
    exe = ffmpeg_executable()

    with tempfile.TemporaryDirectory(prefix=".scantalk-video-", dir=dest.parent) as work:
        audio_file: Path | None = Path(anim.audio_path) if anim.audio_path else None
        if audio_file is None and anim.audio is not None:
            audio_file = Path(work) / "audio.wav"
            write_wav(audio_file, anim)
        with atomic_file(dest, overwrite=overwrite) as tmp:
            cmd = [exe, "-y", "-hide_banner", "-nostdin", "-loglevel", "error",
                   "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{width}x{height}",
                   "-framerate", _rate(anim.fps), "-i", "pipe:0"]
            if audio_file is not None:
                cmd += ["-i", str(audio_file), "-map", "0:v:0", "-map", "1:a:0"]
            cmd += ["-c:v", "libx264", "-preset", preset, "-crf", str(int(crf)),
                    "-pix_fmt", "yuv420p", "-r", _rate(anim.fps)]
            if audio_file is not None:
                # pad with silence, then cut everything at exactly T / fps seconds (-shortest
                # overshoots with apad because of the muxer's buffering)
                cmd += ["-c:a", "aac", "-b:a", audio_bitrate, "-af", "apad",
                        "-t", f"{anim.duration_s:.6f}"]
            cmd += ["-movflags", "+faststart", "-f", "mp4", str(tmp)]
            err_path = Path(work) / "ffmpeg.log"
            t_start = time.perf_counter()
            with open(err_path, "wb") as err:
                proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                        stderr=err)
                assert proc.stdin is not None
                try:
                    for i, frame in enumerate(_rendered(renderer, anim.vertices, n_threads)):
                        proc.stdin.write(frame.tobytes())
                        if progress is not None:
                            progress(i + 1, anim.num_frames)
                    render_s = time.perf_counter() - t_start
                    proc.stdin.close()
                    rc = proc.wait()
                except BrokenPipeError:
                    rc = proc.wait()
                except BaseException:
                    proc.kill()
                    proc.wait()
                    raise
            total_s = time.perf_counter() - t_start
            if rc != 0:
                msg = err_path.read_text(errors="replace").strip().splitlines()[-5:]
                raise ExportError(f"{dest}: ffmpeg failed (exit {rc}): {' | '.join(msg)}")
    info = {"width": width, "height": height, "frames": anim.num_frames,
            "ms_per_frame_render": 1000.0 * render_s / anim.num_frames,
            "ms_per_frame_total": 1000.0 * total_s / anim.num_frames,
            "views": 2 if side_view else 1, "threads": n_threads}
    notes = [] if audio_file is not None else ["no audio given: silent video"]
    log.debug("%s: %.1f ms/frame rendering", dest, info["ms_per_frame_render"])
    return ExportResult(dest, "mp4", [dest], notes=notes, info=info)
