"""The end-to-end inference pipeline shared by ``scantalk animate`` and the Python API.

mesh file -> read -> repair (index map kept) -> align into the model frame (metres, y up,
+z front) -> operators (cached) -> model (geometry descriptor once; audio in overlapping
windows) -> displacements back to the user's frame, units and ORIGINAL vertex order.

Vertices that repair removed (unreferenced vertices, debris) follow the displacement of
the nearest kept vertex; merged duplicates follow their representative. The output has
exactly the input's vertex count and order.
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scantalk.animation import Animation
from scantalk.assets import default_model_path
from scantalk.constants import ENGINES, SAMPLE_RATE
from scantalk.cost import estimate_cost
from scantalk.data.audio import load_audio, load_audio_array
from scantalk.data.tts import Voice, synthesize
from scantalk.errors import ConfigError, MeshError
from scantalk.frames import num_frames
from scantalk.geometry.align import estimate_alignment
from scantalk.geometry.face.cut import MouthCut, cut_mouth_open
from scantalk.geometry.face.features import face_likeness, locate_mouth, nose_tip
from scantalk.geometry.io import read_mesh
from scantalk.geometry.mesh import Mesh
from scantalk.geometry.repair import repair_mesh
from scantalk.nn.windows import model_operators
from scantalk.runtime import ThreadPlan, apply_threads

log = logging.getLogger(__name__)

#: The default guard against meshes that would take very long on a CPU.
DEFAULT_MAX_VERTICES = 250_000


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


def _landmark_points(mesh: Any, landmarks: np.ndarray | None) -> np.ndarray | None:
    """Landmarks as (K, 3) points in the user's frame (vertex ids refer to the input mesh's order)."""
    if landmarks is None:
        return None
    lm = np.asarray(landmarks)
    if lm.ndim == 1:
        if not np.all(np.mod(lm, 1) == 0) or lm.min() < 0 or lm.max() >= mesh.num_vertices:
            raise MeshError(f"{mesh.name}: landmark vertex ids must be integers in 0..{mesh.num_vertices - 1}")
        return mesh.vertices[lm.astype(np.int64)]
    return lm


def _face_report(name: str, model_vertices: np.ndarray, faces: np.ndarray, alignment: Any,
                 warnings: list[str], mouth_cut: bool = True) -> tuple[dict[str, Any], MouthCut | None]:
    """Nose, mouth and the face's centre and radius in the user's frame (the video frames it), and
    the cut that opens a closed mouth for the model (``mouth_cut``; None when not needed or not found)."""

    likeness = face_likeness(model_vertices)
    if not likeness["looks_like_face"]:
        warnings.append(
            f"{name}: does not look like a face in the model frame (no nose found: prominence "
            f"{likeness['nose_prominence_m'] * 1000:.1f} mm): check --up/--forward/--units or pass --landmarks / "
            "--transform; the animation will be meaningless on a mesh that is not a face"
        )
    nose = nose_tip(model_vertices)
    out: dict[str, Any] = {**likeness, "nose_tip_model": nose.tolist()}
    try:
        mouth = locate_mouth(model_vertices, faces, name=name)
    except MeshError as exc:
        out["mouth"] = None
        why = f"no mouth opening found ({exc})"
        centre = nose + np.array([0.0, -0.01, -0.03])
    else:
        out["mouth"] = {"method": mouth.method, "has_opening": mouth.has_opening,
                        "centre_model": mouth.lip_contact.tolist(), "half_width_m": mouth.half_width}
        why = f"{name}: no mouth opening found (lips found by {mouth.method})"
        centre = 0.5 * (nose + mouth.lip_contact) + np.array([0.0, 0.01, -0.03])
    out["mouth_opening"] = bool(out["mouth"] and out["mouth"]["has_opening"])
    cut = cut_mouth_open(model_vertices, faces) if mouth_cut and not out["mouth_opening"] else None
    out["mouth_cut"] = cut.to_dict() if cut is not None else None
    if cut is not None:
        warnings.append(f"{name}: no mouth opening; the model sees it cut open {cut.describe()} "
                        "(--no-mouth-cut feeds the mesh as it is)")
    elif not out["mouth_opening"]:
        warnings.append(f"{why}: the lips will move but cannot part")
    # the face: a sphere of 13 cm around the point between nose and mouth, in the user's frame
    out["focus"] = {"centre": alignment.to_user(centre).tolist(), "radius": 0.13 / alignment.scale}
    return out, cut


@dataclass
class PreparedFace:
    """A mesh made ready for the model: repaired, aligned into the model frame, checked.

    Attributes:
        user_mesh: the mesh as given (its frame, units and vertex order are the output's).
        work: the mesh the model sees (after repair), in the user's frame.
        template: (V_work, 3) float64 vertices of ``work`` in the model frame (metres).
        align: the alignment estimate (``align.alignment`` maps displacements back).
        fixed: the repair result (its ``lift`` maps per-work-vertex values to the input's vertices),
            or None without repair.
        report: what was found and done (input, repair, alignment, face_check, mouth, warnings).
        cut: the closed mouth cut open for the model (:func:`scantalk.geometry.face.cut.cut_mouth_open`),
            or None: the model then sees ``template`` and ``work.faces`` themselves.
    """

    user_mesh: Any
    work: Any
    template: np.ndarray
    align: Any
    fixed: Any
    report: dict[str, Any]
    #: the model's surface operators of ``model_vertices`` (filled on first use, reused by batch and stream)
    operators: Any = None
    cut: MouthCut | None = None

    @property
    def model_vertices(self) -> np.ndarray:
        """(V_model, 3) model-frame vertices the network sees (``template``, plus the cut's copies)."""
        return self.template if self.cut is None else self.cut.vertices

    @property
    def model_faces(self) -> np.ndarray:
        """The faces the network sees (``work.faces``, or the cut's)."""
        return self.work.faces if self.cut is None else self.cut.faces

    def model_operators(self, model: Any) -> Any:
        """The operators ``model`` needs for ``model_vertices`` (computed or read from the cache once)."""
        if self.operators is None:
            self.operators = model_operators(model, self.model_vertices, self.model_faces)
        return self.operators

    def to_user(self, disp: np.ndarray, *, check: bool = True) -> np.ndarray:
        """(T, V_model, 3) model-frame displacements -> (T, V_input, 3) float32 vertices in the input's frame.

        ``check=False`` when the caller validates the result itself (:meth:`Animation.checked`).
        """
        if self.cut is not None:
            disp = self.cut.merge(disp)
        disp_user = self.align.alignment.displacement_to_user(disp).astype(np.float32)
        if self.fixed is not None:
            disp_user = self.fixed.lift(disp_user)
        vertices = self.user_mesh.vertices.astype(np.float32)[None] + disp_user
        if check and not np.isfinite(vertices).all():
            raise MeshError(f"{self.user_mesh.name}: the model produced non-finite vertices; please report this")
        return vertices


def prepare_face(
    mesh: Any,
    *,
    duration_s: float = 0.0,
    fps: float = 30.0,
    scale: float | None = None,
    units: str | None = None,
    up: str | None = None,
    forward: str | None = None,
    transform: np.ndarray | None = None,
    auto_orient: bool = True,
    landmarks: np.ndarray | None = None,
    repair: bool = True,
    max_vertices: int = DEFAULT_MAX_VERTICES,
    mouth_cut: bool = True,
) -> PreparedFace:
    """Read (a path) or take (a Mesh) a face mesh, repair it and put it into the model frame.

    ``duration_s`` and ``fps`` only size the time/memory estimate of the ``max_vertices`` refusal.
    The other arguments are :func:`animate`'s; ``landmarks`` are (68,) or (51,) vertex ids of
    the input mesh or (K, 3) points in its frame. ``mouth_cut``: a face without a mouth opening is
    cut open along its lip contact line for the model (see :mod:`scantalk.geometry.face.cut`).
    """

    user_mesh = mesh if isinstance(mesh, Mesh) else read_mesh(mesh)
    if user_mesh.is_point_cloud:
        raise MeshError(
            f"{user_mesh.name}: is a point cloud (no faces); scantalk animates surfaces. "
            "Reconstruct a surface first (e.g. screened Poisson in MeshLab or Open3D)."
        )
    report: dict[str, Any] = {"input": {"mesh": user_mesh.name, "vertices": user_mesh.num_vertices,
                                        "faces": user_mesh.num_faces}}
    if repair:
        fixed = repair_mesh(user_mesh)
        work = fixed.mesh
        report["repair"] = fixed.report
    else:
        fixed = None
        work = user_mesh
    if work.num_vertices > max_vertices:
        est = estimate_cost(work.num_vertices, int(duration_s * fps))
        raise MeshError(
            f"{user_mesh.name}: {work.num_vertices} vertices is above --max-vertices {max_vertices}; "
            f"this run would take about {est['seconds']:.0f} s and {est['memory_mb'] / 1024:.1f} GB with "
            f"{est['threads']} thread(s) at the current load ({est['load']:.1f}). Decimate the mesh, or raise "
            "--max-vertices if you have the time and memory."
        )
    align = estimate_alignment(
        work.vertices, work.faces, scale=scale, units=units, up=up, forward=forward,
        matrix=transform, auto_orient=auto_orient, landmarks=_landmark_points(user_mesh, landmarks),
        pose_cache=True,
    )
    report["alignment"] = align.to_dict()
    template = align.alignment.to_model(work.vertices)
    warnings = report.setdefault("warnings", [])
    warnings.extend(align.warnings)
    report["face"], cut = _face_report(user_mesh.name, template, work.faces, align.alignment, warnings, mouth_cut)
    report["face_check"] = {k: report["face"][k] for k in ("nose_prominence_m", "looks_like_face")}
    report["mouth_opening"] = report["face"]["mouth_opening"]
    report["mouth_cut"] = report["face"]["mouth_cut"]
    for w in warnings:
        log.warning(w)
    return PreparedFace(user_mesh=user_mesh, work=work, template=template, align=align, fixed=fixed, report=report,
                        cut=cut)


#: ``engine="auto"`` runs the numpy engine for jobs of at most this many vertices x frames: it saves
#: the torch import (a fixed cost) but decodes every vertex-frame more slowly, so larger jobs go to
#: torch. The break-even of the two lines measured by ``benchmarks/animate.py`` (the 5 s and 60 s
#: FLAME jobs on both engines) and the 47k-vertex scan (torch faster) is about 3 million.
NUMPY_ENGINE_MAX_VERTEX_FRAMES = 3_000_000


def numpy_engine(model: Any, device: str, engine: str, vertex_frames: int) -> Any:
    """The numpy engine (:mod:`scantalk.nn.lite`) for this job, or None for the torch path.

    ``engine``: ``"torch"`` never, ``"numpy"`` whenever it can run the model (else a ConfigError),
    ``"auto"`` on the CPU for a checkpoint directory (None = the embedded default) it can run and a
    job of at most :data:`NUMPY_ENGINE_MAX_VERTEX_FRAMES` (mesh vertices x output frames).
    """
    if engine not in ENGINES:
        raise ConfigError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if engine == "torch":
        return None
    if engine == "auto" and vertex_frames > NUMPY_ENGINE_MAX_VERTEX_FRAMES:
        return None
    path = default_model_path() if model is None else model if isinstance(model, (str, Path)) else None
    lite = None
    if path is not None and Path(path).is_dir() and device == "cpu":
        from scantalk.nn.lite import load_lite_model

        lite = load_lite_model(path)
    if engine == "numpy" and lite is None:
        raise ConfigError(
            "the numpy engine runs checkpoint directories with the default model's architecture (Whisper "
            "tiny.en, BiLSTM) on the CPU, once the Whisper conversion is cached (run once with --engine torch); "
            f"it cannot run {model if model is not None else 'this model'} on {device}"
        )
    return lite


def resolve_model(model: Any, device: str = "cpu") -> Any:
    """A loaded model (None = the embedded default, a path = a checkpoint) on ``device``, in eval mode."""
    from scantalk.nn.checkpoint import load_model

    if model is None:
        model = load_model(default_model_path())
    elif isinstance(model, (str, Path)):
        model = load_model(model)
    return model.to(device).eval()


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
    auto_orient: bool = True,
    landmarks: np.ndarray | None = None,
    repair: bool = True,
    max_vertices: int = DEFAULT_MAX_VERTICES,
    mouth_cut: bool = True,
    window_s: float = 20.0,
    overlap_s: float = 1.0,
    encoder_window_s: float | None = None,
    context_s: float = 0.0,
    blend: str = "latent",
    progress: Callable[[int, int], None] | None = None,
    threads: int | ThreadPlan | None = None,
    engine: str = "auto",
) -> Animation:
    """Animate a face mesh from speech.

    Args:
        mesh: a path (OBJ, PLY, OFF, STL), a :class:`~scantalk.geometry.mesh.Mesh`, or a
            :class:`PreparedFace` (then the alignment arguments are not used and its operators are reused).
        audio: an audio file path, a (N,) waveform at 16 kHz, or ``(waveform, sample_rate)``.
        text: text to synthesise with espeak-ng instead of ``audio``.
        voice: espeak-ng voice for ``text`` (default ``en-us``).
        model: a loaded model, a checkpoint path (our directory or a published ``.pth.tar``),
            or None for the embedded default model.
        fps: output frame rate.
        device: torch device for the network.
        scale, units, up, forward, transform, auto_orient, landmarks: how to put the mesh into the model
            frame (see :func:`scantalk.geometry.align.estimate_alignment`).
        repair: clean up the mesh first (recommended for scans; the identity on clean meshes).
        max_vertices: refuse larger meshes (after repair) with an estimate of time and memory.
        mouth_cut: cut a closed mouth open along its lip contact line for the model (the output keeps
            the input's vertices and faces; see :mod:`scantalk.geometry.face.cut`).
        window_s, overlap_s: the audio window and the cross-faded overlap, in seconds.
        encoder_window_s: the audio encoder's padded window in seconds (None = its full window, 30 s
            for Whisper; see :func:`scantalk.nn.windows.encoder_window`).
        context_s: seconds of past audio each window's audio encoder also sees (default 0).
        blend: "latent" (default: cross-fade the audio latents and decode each frame once) or "output"
            (cross-fade the decoded windows); :class:`scantalk.stream.FaceStream` with the same
            window, look-ahead (= overlap), encoder window, context and blend gives the same frames.
        progress: called as ``progress(done, total)`` after each window.
        threads: torch/BLAS threads; None or 0 = the automatic choice of :mod:`scantalk.runtime`
            (the usable cores minus the current load, so that shared cores are never oversubscribed),
            or a :class:`~scantalk.runtime.ThreadPlan` already decided (a batch keeps one plan).
        engine: ``"auto"`` (default), ``"torch"`` or ``"numpy"``: see :func:`numpy_engine`. Both engines
            compute the same function (tested to float32 rounding); numpy skips importing torch.

    Returns:
        an :class:`Animation` with (T, V, 3) float32 vertices in the input's frame, units and
        vertex order.
    """
    t_start = time.perf_counter()
    if fps <= 0 or not np.isfinite(fps):
        raise ConfigError(f"fps must be a positive number, got {fps}")
    waveform, audio_path = _load_waveform(audio, text, voice)
    duration = waveform.shape[0] / SAMPLE_RATE
    plan = apply_threads(threads, torch_too=False)  # torch's pools too once the torch engine is chosen
    face = mesh if isinstance(mesh, PreparedFace) else prepare_face(
        mesh, duration_s=duration, fps=fps, scale=scale, units=units, up=up, forward=forward,
        transform=transform, auto_orient=auto_orient, landmarks=landmarks, repair=repair,
        max_vertices=max_vertices, mouth_cut=mouth_cut,
    )
    lite = numpy_engine(model, device, engine, face.model_vertices.shape[0] * num_frames(waveform.shape[0], fps))
    if lite is None:
        plan = apply_threads(plan)
    report = copy.deepcopy(face.report)
    report["runtime"] = plan.to_dict()
    report["audio"] = {"path": audio_path, "text": text, "duration_s": duration}
    if float(np.abs(waveform).max(initial=0.0)) < 1e-4:
        report["warnings"].append("silent audio: the face will stay (almost) neutral")
        log.warning(report["warnings"][-1])
    report["runtime"]["engine"] = "numpy" if lite is not None else "torch"
    windows = dict(window_s=window_s, overlap_s=overlap_s, encoder_window_s=encoder_window_s, context_s=context_s,
                   blend=blend, progress=progress)
    if lite is not None:
        from scantalk.nn.lite import predict_displacements as predict_numpy

        t_ops = time.perf_counter()
        operators = face.model_operators(lite)
        t_ops = time.perf_counter() - t_ops
        disp, timings = predict_numpy(lite, face.model_vertices, operators, waveform, fps, workers=plan.frame_workers,
                                      **windows)
    else:
        from scantalk.nn.inference import predict_displacements

        model = resolve_model(model, device)
        t_ops = time.perf_counter()
        operators = face.model_operators(model)
        t_ops = time.perf_counter() - t_ops
        disp, timings = predict_displacements(model, face.model_vertices, face.model_faces, waveform, fps,
                                              operators=operators, device=device, **windows)
    timings["operators_s"] = t_ops
    vertices = face.to_user(disp, check=False)  # Animation.checked below is the one check
    timings["total_s"] = time.perf_counter() - t_start
    report["timings"] = timings
    report["output"] = {"frames": int(vertices.shape[0]), "fps": fps, "vertices": int(vertices.shape[1])}
    # The one check of the result (finite, faces in range); exporters do not scan it again.
    return Animation.checked(
        vertices, face.user_mesh.faces, fps, audio=waveform, audio_path=audio_path, sample_rate=SAMPLE_RATE,
        report=report, name=f"{face.user_mesh.name} (animated)", error=MeshError,
    )
