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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from scantalk.errors import AudioError, ConfigError, MeshError

log = logging.getLogger(__name__)

SAMPLE_RATE = 16_000
#: The default guard against meshes that would take very long on a CPU.
DEFAULT_MAX_VERTICES = 250_000
#: The audio encoders' receptive field: 25 ms at 16 kHz.
MIN_SAMPLES = 400


@dataclass
class Animation:
    """A speech-driven animation of one mesh.

    Attributes:
        vertices: (T, V, 3) float32, in the input mesh's own frame, units and vertex order.
        faces: (F, 3) int64 faces of the input mesh (None for a point cloud).
        fps: frames per second.
        audio: (N,) float32 mono waveform at ``sample_rate`` (for video muxing), or None.
        audio_path: the audio file the animation was driven by, if any.
        sample_rate: audio sample rate in Hz.
        report: what the pipeline decided and measured (JSON-serialisable).
    """

    vertices: np.ndarray
    faces: np.ndarray | None
    fps: float
    audio: np.ndarray | None = None
    audio_path: str | None = None
    sample_rate: int = SAMPLE_RATE
    report: dict[str, Any] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def duration_s(self) -> float:
        return self.num_frames / float(self.fps)

    def save(self, path: str | Path, *, format: str | None = None, overwrite: bool = False, **options: Any) -> Any:
        """Write the animation; the format comes from the extension or ``format``.

        Returns the exporter's :class:`~scantalk.export.ExportResult` (``.path``, ``.files``, ``.notes``).
        """
        from scantalk.export import detect_format, write_animation

        fmt = detect_format(path, format).name
        for key, value in self._format_defaults(fmt).items():
            options.setdefault(key, value)
        audio = (self.audio, self.sample_rate) if self.audio is not None else None
        return write_animation(
            path,
            self.vertices,
            self.faces,
            self.fps,
            audio_path=self.audio_path,
            audio=audio,
            format=format,
            overwrite=overwrite,
            **options,
        )


    def _format_defaults(self, fmt: str) -> dict[str, Any]:
        """Options that follow from the user's frame: units for USD, view axes for video."""
        transform = self.report.get("alignment", {}).get("transform")
        if transform is None:
            return {}
        scale = float(transform["scale"])
        rotation = np.asarray(transform["rotation"], dtype=np.float64)
        if fmt == "usd":
            return {"meters_per_unit": scale}
        if fmt == "mp4":
            # The model frame looks +z with y up; express those axes in the user's frame.
            return {"forward": tuple(rotation.T @ [0.0, 0.0, 1.0]), "up": tuple(rotation.T @ [0.0, 1.0, 0.0])}
        return {}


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
    from scantalk.data.audio import load_audio, load_audio_array

    if text is not None:
        if audio is not None:
            raise ConfigError("give either an audio file or --text, not both")
        from scantalk.data.synthetic.speech import Voice, synthesize

        speech = synthesize(text, Voice(voice or "en-us"), sample_rate=SAMPLE_RATE)
        return load_audio_array(speech.audio, speech.sample_rate), None
    if audio is None:
        raise ConfigError("no audio: give an audio file or text to synthesise")
    if isinstance(audio, (str, Path)):
        return load_audio(audio, SAMPLE_RATE), str(audio)
    if isinstance(audio, tuple) and len(audio) == 2:
        return load_audio_array(np.asarray(audio[0]), int(audio[1])), None
    return load_audio_array(np.asarray(audio), SAMPLE_RATE), None


def _window_plan(total_frames: int, fps: float, window_s: float, overlap_s: float) -> list[tuple[int, int]]:
    """Frame ranges [a, b) of overlapping windows that cover [0, total_frames)."""
    win = max(int(round(window_s * fps)), 8)
    ovl = min(max(int(round(overlap_s * fps)), 0), win // 2)
    if total_frames <= win:
        return [(0, total_frames)]
    plan = []
    a = 0
    while True:
        b = min(a + win, total_frames)
        plan.append((a, b))
        if b == total_frames:
            break
        a = b - ovl
    # Avoid a last window too short for the audio encoder: merge it into the previous one.
    if len(plan) > 1 and plan[-1][1] - plan[-1][0] < max(ovl + 4, win // 4):
        plan[-2] = (plan[-2][0], total_frames)
        plan.pop()
    return plan


def _blend_weights(n: int, ramp_in: int, ramp_out: int) -> np.ndarray:
    """Per-frame weights: linear ramps over the overlaps so neighbouring windows sum to 1."""
    w = np.ones(n, dtype=np.float32)
    if ramp_in > 0:
        w[:ramp_in] = (np.arange(ramp_in, dtype=np.float32) + 1.0) / (ramp_in + 1.0)
    if ramp_out > 0:
        w[n - ramp_out :] = np.minimum(
            w[n - ramp_out :], 1.0 - (np.arange(ramp_out, dtype=np.float32) + 1.0) / (ramp_out + 1.0)
        )
    return w


def predict_displacements(
    model: Any,
    template: np.ndarray,
    faces: np.ndarray,
    waveform: np.ndarray,
    fps: float,
    *,
    device: str = "cpu",
    window_s: float = 20.0,
    overlap_s: float = 1.0,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[np.ndarray, dict[str, float]]:
    """Model-frame displacements (T, V, 3) float32 for a (V, 3) template in metres.

    Long audio is processed in overlapping windows (``window_s`` seconds, ``overlap_s``
    overlap) whose displacements are cross-faded linearly, so memory is bounded by the
    window, not the file. T = round(seconds * fps): the animation lasts as long as the audio.
    """
    from scantalk.geometry.cache import get_operators
    from scantalk.nn.diffusion_net import TorchOperators

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    cfg = model.config
    ops = get_operators(template, faces, k_eig=cfg.k_eig, eps_mode=cfg.eps_mode)
    timings["operators_s"] = time.perf_counter() - t0
    tops = TorchOperators.from_surface(ops, device=device)

    # One frame per 1/fps of audio, so the animation lasts exactly as long as the speech
    # (ScanTalk's predict uses int(n50 / 50 * fps), which drops up to a frame and a CNN hop).
    total = int(round(waveform.shape[0] / SAMPLE_RATE * fps))
    if total < 1 or waveform.shape[0] < MIN_SAMPLES:
        raise AudioError(
            f"the audio is too short ({waveform.shape[0] / SAMPLE_RATE * 1000:.0f} ms) for one frame at {fps:g} fps"
        )
    plan = _window_plan(total, fps, window_s, overlap_s)
    out = np.zeros((total, template.shape[0], 3), dtype=np.float32)
    weight = np.zeros(total, dtype=np.float32)
    t1 = time.perf_counter()
    tmpl = torch.as_tensor(template, dtype=torch.float32, device=device)
    with torch.inference_mode():
        geometry = model.encode_mesh(tmpl, tops)
        timings["mesh_encoder_s"] = time.perf_counter() - t1
        audio_s = decode_s = 0.0
        for i, (a, b) in enumerate(plan):
            s0 = int(round(a / fps * SAMPLE_RATE))
            s1 = min(int(round(b / fps * SAMPLE_RATE)), waveform.shape[0])
            chunk = waveform[s0:s1]
            ta = time.perf_counter()
            wav = torch.as_tensor(chunk, dtype=torch.float32, device=device)[None]
            latent = model.encode_audio(wav, b - a)[0]
            tb = time.perf_counter()
            disp = model.decode(geometry, latent, tops).float().cpu().numpy()
            tc = time.perf_counter()
            audio_s += tb - ta
            decode_s += tc - tb
            ramp_in = (plan[i - 1][1] - a) if i > 0 else 0
            ramp_out = (b - plan[i + 1][0]) if i + 1 < len(plan) else 0
            w = _blend_weights(b - a, ramp_in, ramp_out)
            out[a:b] += disp * w[:, None, None]
            weight[a:b] += w
            if progress is not None:
                progress(i + 1, len(plan))
    out /= weight[:, None, None]
    timings["audio_encoder_s"] = audio_s
    timings["decoder_s"] = decode_s
    timings["windows"] = float(len(plan))
    return out, timings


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
    from scantalk.geometry.align import estimate_alignment, face_likeness
    from scantalk.geometry.inspect import find_mouth_opening
    from scantalk.geometry.io import read_mesh
    from scantalk.geometry.mesh import Mesh
    from scantalk.geometry.repair import repair_mesh
    from scantalk.nn.checkpoint import load_model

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
        from scantalk.assets import default_model_path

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
    if not np.isfinite(vertices).all():
        raise MeshError(f"{user_mesh.name}: the model produced non-finite vertices; please report this")
    timings["total_s"] = time.perf_counter() - t_start
    report["timings"] = timings
    report["output"] = {"frames": int(vertices.shape[0]), "fps": fps, "vertices": int(vertices.shape[1])}
    return Animation(
        vertices=vertices,
        faces=user_mesh.faces,
        fps=float(fps),
        audio=waveform,
        audio_path=audio_path,
        sample_rate=SAMPLE_RATE,
        report=report,
    )
