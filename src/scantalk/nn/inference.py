"""The one inference path: a model's operators, the frame-count rule and windowed prediction.

Used by the pipeline (``scantalk.animate``), the evaluation runner, the trainer's validation
and :meth:`ScanTalk.predict`, so that every caller computes the same operators (the model
config's ``k_eig``, ``operator_method`` and ``eps_mode``) and the same number of frames.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch

from scantalk.constants import SAMPLE_RATE
from scantalk.errors import ConfigError
from scantalk.frames import num_frames
from scantalk.geometry.cache import get_operators
from scantalk.geometry.operators import SurfaceOperators
from scantalk.nn.diffusion_net import TorchOperators

__all__ = [
    "blend_weights",
    "encoder_window",
    "merge_threshold",
    "predict_window",
    "window_frames",
    "window_samples",
    "model_operators",
    "num_frames",
    "predict_displacements",
    "window_plan",
]


def model_operators(model: Any, vertices: np.ndarray, faces: np.ndarray | None) -> SurfaceOperators:
    """The surface operators a model was trained with, for a (V, 3) mesh in the model frame (metres).

    Uses the model config's ``k_eig``, ``operator_method`` and ``eps_mode`` through the operator cache.
    """
    cfg = model.config
    return get_operators(vertices, faces, k_eig=cfg.k_eig, method=cfg.operator_method, eps_mode=cfg.eps_mode)


def window_frames(fps: float, window_s: float, overlap_s: float) -> tuple[int, int]:
    """(window, overlap) in frames for windows of ``window_s`` seconds sharing ``overlap_s`` seconds:
    the window at least 8 frames, the overlap at most half of it."""
    win = max(int(round(window_s * fps)), 8)
    return win, min(max(int(round(overlap_s * fps)), 0), win // 2)


def merge_threshold(win: int, ovl: int) -> int:
    """A last window shorter than this (frames) is merged into the previous one (too short for the encoder)."""
    return max(ovl + 4, win // 4)


def window_plan(total_frames: int, fps: float, window_s: float, overlap_s: float) -> list[tuple[int, int]]:
    """Frame ranges [a, b) of overlapping windows (``window_s`` long, ``overlap_s`` shared, in seconds)
    that cover [0, total_frames).

    Window k starts at ``k * (win - ovl)``; a stream can therefore compute window k as soon as it
    knows the audio lasts at least ``(k + 1) * (win - ovl) + merge_threshold(win, ovl)`` frames
    (then window k is neither the last one nor merged with it): see :mod:`scantalk.stream`.
    """
    win, ovl = window_frames(fps, window_s, overlap_s)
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
    if len(plan) > 1 and plan[-1][1] - plan[-1][0] < merge_threshold(win, ovl):
        plan[-2] = (plan[-2][0], total_frames)
        plan.pop()
    return plan


def blend_weights(n: int, ramp_in: int, ramp_out: int) -> np.ndarray:
    """(n,) float32 per-frame weights: linear ramps over the overlaps so that neighbouring windows sum to 1."""
    w = np.ones(n, dtype=np.float32)
    if ramp_in > 0:
        w[:ramp_in] = (np.arange(ramp_in, dtype=np.float32) + 1.0) / (ramp_in + 1.0)
    if ramp_out > 0:
        w[n - ramp_out :] = np.minimum(
            w[n - ramp_out :], 1.0 - (np.arange(ramp_out, dtype=np.float32) + 1.0) / (ramp_out + 1.0)
        )
    return w


def window_samples(a: int, b: int, fps: float, num_samples: int) -> tuple[int, int]:
    """The sample range [s0, s1) at 16 kHz of frames [a, b) (clipped to the audio's ``num_samples``)."""
    return int(round(a / fps * SAMPLE_RATE)), min(int(round(b / fps * SAMPLE_RATE)), int(num_samples))


#: Whisper encoder positions per second of audio (two 10 ms mel frames per position)
_POSITIONS_PER_S = 50


@contextmanager
def encoder_window(model: Any, seconds: float | None) -> Iterator[None]:
    """Within the block, the model's audio encoder encodes audio that fits in ``seconds`` as ONE padded
    window of that length instead of its full window (Whisper: 30 s, 1500 positions), then restores it.

    None keeps the full window (what the training features use). A shorter window is several times
    faster on short audio (streaming windows of a second or two) and changes the output a little
    (the attention sees less padding; ``benchmarks/whisper_window.py`` measures how much). Encoders
    without a fixed window (HuBERT, wav2vec 2.0, WavLM) ignore it.
    """
    enc = getattr(model, "audio_encoder", None)
    if seconds is None or not hasattr(enc, "inference_positions"):
        yield
        return
    if not (np.isfinite(seconds) and seconds > 0):
        raise ConfigError(f"the encoder window must be a positive number of seconds, got {seconds}")
    full = int(enc.config.max_source_positions)
    old = enc.inference_positions
    enc.inference_positions = min(full, max(1, int(round(seconds * _POSITIONS_PER_S))))
    try:
        yield
    finally:
        enc.inference_positions = old


def predict_window(model: Any, geometry: torch.Tensor, tops: TorchOperators, waveform: np.ndarray,
                   frames: int, device: str = "cpu") -> tuple[np.ndarray, float, float]:
    """One window: (frames, V, 3) float32 model-frame displacements of a waveform slice, and the
    audio-encoder and decoder seconds. Call under ``torch.inference_mode()``."""
    ta = time.perf_counter()
    wav = torch.as_tensor(waveform, dtype=torch.float32, device=device)[None]
    latent = model.encode_audio(wav, frames)[0]
    tb = time.perf_counter()
    disp = model.decode(geometry, latent, tops).float().cpu().numpy()
    return disp, tb - ta, time.perf_counter() - tb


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
        progress: called as ``progress(done, total)`` after each window.

    Returns:
        the displacements and timings in seconds (``operators_s``, ``mesh_encoder_s``,
        ``audio_encoder_s``, ``decoder_s``) plus ``windows``.
    """
    timings: dict[str, float] = {}
    total = num_frames(waveform.shape[0], fps)
    t0 = time.perf_counter()
    ops = operators if operators is not None else model_operators(model, template, faces)
    timings["operators_s"] = time.perf_counter() - t0
    tops = TorchOperators.from_surface(ops, device=device)
    plan = window_plan(total, fps, window_s, overlap_s)
    out = np.zeros((total, template.shape[0], 3), dtype=np.float32)
    weight = np.zeros(total, dtype=np.float32)
    t1 = time.perf_counter()
    tmpl = torch.as_tensor(template, dtype=torch.float32, device=device)
    with torch.inference_mode(), encoder_window(model, encoder_window_s):
        geometry = model.encode_mesh(tmpl, tops)
        timings["mesh_encoder_s"] = time.perf_counter() - t1
        audio_s = decode_s = 0.0
        for i, (a, b) in enumerate(plan):
            s0, s1 = window_samples(a, b, fps, waveform.shape[0])
            disp, enc_s, dec_s = predict_window(model, geometry, tops, waveform[s0:s1], b - a, device)
            audio_s += enc_s
            decode_s += dec_s
            ramp_in = (plan[i - 1][1] - a) if i > 0 else 0
            ramp_out = (b - plan[i + 1][0]) if i + 1 < len(plan) else 0
            w = blend_weights(b - a, ramp_in, ramp_out)
            out[a:b] += disp * w[:, None, None]
            weight[a:b] += w
            if progress is not None:
                progress(i + 1, len(plan))
    out /= weight[:, None, None]
    timings["audio_encoder_s"] = audio_s
    timings["decoder_s"] = decode_s
    timings["windows"] = float(len(plan))
    return out, timings
