"""The end-to-end inference pipeline shared by ``scantalk animate`` and the Python API.

mesh file -> read -> repair (index map kept) -> align into the model frame (metres, y up,
+z front) -> operators (cached) -> model (geometry descriptor once; audio in overlapping
windows) -> displacements back to the user's frame, units and ORIGINAL vertex order.

Vertices that repair removed (unreferenced vertices, debris) follow the displacement of
the nearest kept vertex; merged duplicates follow their representative. The output has
exactly the input's vertex count and order.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from scantalk.animation import Animation
from scantalk.assets import default_model_path
from scantalk.constants import SAMPLE_RATE
from scantalk.data.audio import load_audio, load_audio_array
from scantalk.data.tts import Voice, synthesize
from scantalk.errors import ConfigError, MeshError
from scantalk.geometry.align import estimate_alignment, face_likeness
from scantalk.geometry.inspect import find_mouth_opening
from scantalk.geometry.io import read_mesh
from scantalk.geometry.mesh import Mesh
from scantalk.geometry.repair import repair_mesh
from scantalk.nn.checkpoint import load_model
from scantalk.nn.inference import predict_displacements

log = logging.getLogger(__name__)

#: The default guard against meshes that would take very long on a CPU.
DEFAULT_MAX_VERTICES = 250_000


def estimate_cost(num_vertices: int, num_frames: int, threads: int = 2) -> dict[str, float]:
    """Rough time (s) and memory (MB) of inference, measured on 2 CPU cores.

    Linear in V and T: about 2.5 us per vertex-frame in the decoder on one core at width 32,
    and about 0.25 KB per vertex-frame of activations in a 16-frame chunk plus the output.
    """
    vf = float(num_vertices) * float(num_frames)
    seconds = 2.5e-6 * vf / max(1, min(threads, 2)) + 1.0e-4 * num_vertices + 2.0
    memory_mb = (
        num_vertices * 16 * 32 * 4 * 12 / 1e6  # one decoder chunk of activations
        + num_vertices * 128 * 8 * 3 / 1e6  # eigenbasis (float64 + float32 copies)
        + vf * 3 * 4 * 2 / 1e6  # displacements + output
        + 600.0  # interpreter, torch, audio encoder
    )
    return {"seconds": seconds, "memory_mb": memory_mb}


def _load_waveform(audio: Any, text: str | None, voice: str | None) -> tuple[np.ndarray, str | None]:
    if text is not None:
        if audio is not None:
            raise ConfigError("give either an audio file or --text, not both")

        speech = synthesize(text, Voice(voice or "en-us"), sample_rate=SAMPLE_RATE)
        return load_audio_array(speech.audio, speech.sample_rate), None
    if audio is None:
        raise ConfigError("no audio: give an audio file or text to synthesise")
    if isinstance(audio, (str, Path)):
        return load_audio(audio, SAMPLE_RATE), str(Path(audio).resolve())
    if isinstance(audio, tuple) and len(audio) == 2:
        return load_audio_array(np.asarray(audio[0]), int(audio[1])), None
    return load_audio_array(np.asarray(audio), SAMPLE_RATE), None


def animate(
    mesh: Any,
    audio: Any = None,
    *,
    text: str | None = None,
    voice: str | None = None,
    model: Any = None,
    fps: float = 30.0,
    device: str = "cpu",
    scale: float | None = None,
    units: str | None = None,
    up: str | None = None,
    forward: str | None = None,
    transform: np.ndarray | None = None,
    auto_orient: bool = False,
    repair: bool = True,
    max_vertices: int = DEFAULT_MAX_VERTICES,
    window_s: float = 20.0,
    overlap_s: float = 1.0,
    progress: Callable[[int, int], None] | None = None,
) -> Animation:
    """Animate a face mesh from speech.

    Args:
        mesh: a path (OBJ, PLY, OFF, STL) or a :class:`~scantalk.geometry.mesh.Mesh`.
        audio: an audio file path, a (N,) waveform at 16 kHz, or ``(waveform, sample_rate)``.
        text: text to synthesise with espeak-ng instead of ``audio``.
        voice: espeak-ng voice for ``text`` (default ``en-us``).
        model: a loaded model, a checkpoint path (our directory or a published ``.pth.tar``),
            or None for the embedded default model.
        fps: output frame rate.
        device: torch device for the network.
        scale, units, up, forward, transform, auto_orient: how to put the mesh into the model
            frame (see :func:`scantalk.geometry.align.estimate_alignment`).
        repair: clean up the mesh first (recommended for scans; the identity on clean meshes).
        max_vertices: refuse larger meshes (after repair) with an estimate of time and memory.
        window_s, overlap_s: the audio window and the cross-faded overlap, in seconds.
        progress: called as ``progress(done, total)`` after each window.

    Returns:
        an :class:`Animation` with (T, V, 3) float32 vertices in the input's frame, units and
        vertex order.
    """

    t_start = time.perf_counter()
    if fps <= 0 or not np.isfinite(fps):
        raise ConfigError(f"fps must be a positive number, got {fps}")
    user_mesh = mesh if isinstance(mesh, Mesh) else read_mesh(mesh)
    if user_mesh.is_point_cloud:
        raise MeshError(
            f"{user_mesh.name}: is a point cloud (no faces); scantalk animates surfaces. "
            "Reconstruct a surface first (e.g. screened Poisson in MeshLab or Open3D)."
        )
    report: dict[str, Any] = {"input": {"mesh": user_mesh.name, "vertices": user_mesh.num_vertices,
                                        "faces": user_mesh.num_faces}}
    waveform, audio_path = _load_waveform(audio, text, voice)
    duration = waveform.shape[0] / SAMPLE_RATE
    report["audio"] = {"path": audio_path, "text": text, "duration_s": duration}
    if float(np.abs(waveform).max(initial=0.0)) < 1e-4:
        report.setdefault("warnings", []).append("silent audio: the face will stay (almost) neutral")

    if repair:
        fixed = repair_mesh(user_mesh)
        work = fixed.mesh
        report["repair"] = fixed.report
    else:
        fixed = None
        work = user_mesh
    if work.num_vertices > max_vertices:
        est = estimate_cost(work.num_vertices, int(duration * fps))
        raise MeshError(
            f"{user_mesh.name}: {work.num_vertices} vertices is above --max-vertices {max_vertices}; "
            f"this run would take about {est['seconds']:.0f} s and {est['memory_mb'] / 1024:.1f} GB on 2 CPU "
            "cores. Decimate the mesh, or raise --max-vertices if you have the time and memory."
        )
    align = estimate_alignment(
        work.vertices, work.faces, scale=scale, units=units, up=up, forward=forward,
        matrix=transform, auto_orient=auto_orient,
    )
    report["alignment"] = align.to_dict()
    template = align.alignment.to_model(work.vertices)
    warnings = report.setdefault("warnings", [])
    warnings.extend(align.warnings)
    likeness = face_likeness(template)
    report["face_check"] = likeness
    if not likeness["looks_like_face"]:
        warnings.append(
            f"{user_mesh.name}: does not look like a face in the model frame (no nose found: prominence "
            f"{likeness['nose_prominence_m'] * 1000:.1f} mm): check --up/--forward/--units; the animation "
            "will be meaningless on a mesh that is not a face"
        )
    mouth = find_mouth_opening(template, work.faces)
    report["mouth_opening"] = bool(mouth["likely"])
    if not mouth["likely"]:
        warnings.append(
            f"{user_mesh.name}: no mouth opening found ({mouth['reason']}): the lips will move but cannot part"
        )
    for w in warnings:
        log.warning(w)

    if model is None:
        model = load_model(default_model_path())
    elif isinstance(model, (str, Path)):
        model = load_model(model)
    model = model.to(device).eval()
    disp, timings = predict_displacements(
        model, template, work.faces, waveform, fps, device=device,
        window_s=window_s, overlap_s=overlap_s, progress=progress,
    )
    disp_user = align.alignment.displacement_to_user(disp).astype(np.float32)
    if fixed is not None:
        disp_user = fixed.lift(disp_user)
    vertices = user_mesh.vertices.astype(np.float32)[None] + disp_user
    timings["total_s"] = time.perf_counter() - t_start
    report["timings"] = timings
    report["output"] = {"frames": int(vertices.shape[0]), "fps": fps, "vertices": int(vertices.shape[1])}
    # The one check of the result (finite, faces in range); exporters do not scan it again.
    return Animation.checked(
        vertices, user_mesh.faces, fps, audio=waveform, audio_path=audio_path, sample_rate=SAMPLE_RATE,
        report=report, name=f"{user_mesh.name} (animated)", error=MeshError,
    )
