"""The one (torch) inference path: a model's operators, the frame-count rule and windowed prediction.

Used by the pipeline (``scantalk.animate``), the evaluation runner, the trainer's validation
and :meth:`ScanTalk.predict`, so that every caller computes the same operators (the model
config's ``k_eig``, ``operator_method`` and ``eps_mode``) and the same number of frames.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from scantalk.constants import SAMPLE_RATE
from scantalk.frames import num_frames
from scantalk.geometry.operators import SurfaceOperators
from scantalk.nn.diffusion_net import TorchOperators
from scantalk.nn.windows import (
    blend_weights,
    context_frames,
    encoder_window,
    merge_threshold,
    minus_rest,
    model_operators,
    run_windows,
    window_frames,
    window_plan,
    window_samples,
)

__all__ = [
    "blend_weights",
    "encoder_window",
    "merge_threshold",
    "decode_latent",
    "encode_latent",
    "window_frames",
    "window_samples",
    "model_operators",
    "num_frames",
    "predict_displacements",
    "rest_offset",
    "silence_latent",
    "window_plan",
]

SILENCE_S = 3.0  # seconds of digital silence whose latent is the rest latent


def silence_latent(model: Any, seconds: float = SILENCE_S, device: str = "cpu") -> tuple[float, ...]:
    """The model's audio latent of silence: the time-mean of its latent for ``seconds`` of zero
    samples, as ``ScanTalkConfig.rest_latent`` takes it (a tuple of ``config.latent`` floats)."""
    wav = np.zeros(int(round(seconds * SAMPLE_RATE)), dtype=np.float32)
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            lat = encode_latent(model, wav, num_frames(wav.shape[0], model.config.fps), device)
    finally:
        model.train(was_training)
    return tuple(float(x) for x in lat.astype(np.float64).mean(axis=0))


def rest_offset(model: Any, geometry: torch.Tensor, tops: TorchOperators) -> np.ndarray | None:
    """(V, 3) float32 the model's rest displacement (metres) that inference subtracts from every frame,
    or None when its config has no ``rest_latent``. Call under ``torch.inference_mode()``."""
    rest = model.rest_displacement(geometry, tops)
    return None if rest is None else rest.float().cpu().numpy()


def encode_latent(model: Any, waveform: np.ndarray, frames: int, device: str = "cpu") -> np.ndarray:
    """(frames, h) float32 audio latent of a (N,) 16 kHz waveform slice. Call under ``torch.inference_mode()``."""
    wav = torch.as_tensor(waveform, dtype=torch.float32, device=device)[None]
    return model.encode_audio(wav, frames)[0].float().cpu().numpy()


def decode_latent(model: Any, geometry: torch.Tensor, tops: TorchOperators, latent: np.ndarray,
                  device: str = "cpu") -> np.ndarray:
    """(n, V, 3) float32 model-frame displacements of (n, h) audio latents. Call under ``torch.inference_mode()``."""
    lat = torch.as_tensor(latent, dtype=torch.float32, device=device)
    return model.decode(geometry, lat, tops).float().cpu().numpy()


def predict_displacements(
    model: Any,
    template: np.ndarray,
    faces: np.ndarray | None,
    waveform: np.ndarray,
    fps: float,
    *,
    operators: SurfaceOperators | None = None,
    device: str = "cpu",
    window_s: float = 20.0,
    overlap_s: float = 1.0,
    encoder_window_s: float | None = None,
    context_s: float = 0.0,
    blend: str = "latent",
    progress: Callable[[int, int], None] | None = None,
) -> tuple[np.ndarray, dict[str, float]]:
    """Model-frame displacements (T, V, 3) float32 for a (V, 3) template in metres.

    Args:
        model: a :class:`~scantalk.nn.scantalk.ScanTalk` in eval mode.
        template: (V, 3) neutral mesh in the model frame (metres).
        faces: (F, 3) triangles of the template.
        waveform: (N,) float32 mono speech at 16 kHz.
        fps: output frame rate; T = :func:`num_frames` (N, fps).
        operators: precomputed :func:`model_operators` of the template (computed when None).
        window_s, overlap_s: long audio runs in windows of ``window_s`` seconds whose
            ``overlap_s`` overlaps are cross-faded linearly, so memory is bounded by the window.
        encoder_window_s: the audio encoder's padded window (see :func:`encoder_window`); None = its full one.
        context_s: seconds of past audio each window's audio encoder also sees.
        blend: "latent" (cross-fade the audio latents, decode each frame once; default) or "output"
            (cross-fade the displacements); see :data:`scantalk.constants.WINDOW_BLENDS`.
        progress: called as ``progress(done, total)`` after each window.

    Returns:
        the displacements (minus the model's rest displacement, when its config has a
        ``rest_latent``) and timings in seconds (``operators_s``, ``mesh_encoder_s``,
        ``audio_encoder_s``, ``decoder_s``) plus ``windows``.
    """
    timings: dict[str, float] = {}
    total = num_frames(waveform.shape[0], fps)
    t0 = time.perf_counter()
    ops = operators if operators is not None else model_operators(model, template, faces)
    timings["operators_s"] = time.perf_counter() - t0
    tops = TorchOperators.from_surface(ops, device=device)
    plan = window_plan(total, fps, window_s, overlap_s, context_s)
    t1 = time.perf_counter()
    tmpl = torch.as_tensor(template, dtype=torch.float32, device=device)
    with torch.inference_mode(), encoder_window(model, encoder_window_s):
        geometry = model.encode_mesh(tmpl, tops)
        rest = rest_offset(model, geometry, tops)
        timings["mesh_encoder_s"] = time.perf_counter() - t1
        out, audio_s, decode_s = run_windows(
            plan, fps, waveform.shape[0], lambda s0, s1, n: encode_latent(model, waveform[s0:s1], n, device),
            minus_rest(lambda latent: decode_latent(model, geometry, tops, latent, device), rest),
            context=context_frames(fps, context_s), blend=blend, progress=progress)
    timings["audio_encoder_s"] = audio_s
    timings["decoder_s"] = decode_s
    timings["windows"] = float(len(plan))
    return out, timings
