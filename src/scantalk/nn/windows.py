"""The torch-free arithmetic of inference: a model's operators and the audio windows.

Shared by the torch path (:mod:`scantalk.nn.inference`), the numpy engine (:mod:`scantalk.nn.lite`)
and streaming (:mod:`scantalk.stream`), so that all of them cut long audio into the same windows.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from scantalk.constants import SAMPLE_RATE, WINDOW_BLENDS
from scantalk.errors import ConfigError
from scantalk.geometry.cache import get_operators
from scantalk.geometry.operators import SurfaceOperators

__all__ = ["POSITIONS_PER_S", "blend_weights", "context_frames", "cross_fade_into", "encoder_window",
           "merge_threshold", "minus_rest", "model_operators", "run_windows", "whisper_window_positions", "window_frames",
           "window_plan", "window_samples"]

#: Whisper encoder positions per second of audio (two 10 ms mel frames per position)
POSITIONS_PER_S = 50


def model_operators(model: Any, vertices: np.ndarray, faces: np.ndarray | None) -> SurfaceOperators:
    """The surface operators a model was trained with, for a (V, 3) mesh in the model frame (metres).

    Uses the model config's ``k_eig``, ``operator_method`` and ``eps_mode`` through the operator cache.
    """
    cfg = model.config
    return get_operators(vertices, faces, k_eig=cfg.k_eig, method=cfg.operator_method, eps_mode=cfg.eps_mode)


def window_frames(fps: float, window_s: float, overlap_s: float) -> tuple[int, int]:
    """(window, overlap) in frames for windows of ``window_s`` seconds sharing ``overlap_s`` seconds:
    the window at least 8 frames, the overlap shorter than it (a hop of at least one frame).

    An overlap above half the window puts a frame in more than two windows; the cross-fade weights
    (:func:`blend_weights`) are then normalised by their sum. That is how a stream gets a look-ahead
    longer than its hop (``blend="latent"`` decodes each frame once all the same)."""
    win = max(int(round(window_s * fps)), 8)
    return win, min(max(int(round(overlap_s * fps)), 0), win - 1)


def context_frames(fps: float, context_s: float) -> int:
    """Frames of past audio each window's audio encoder also sees (``context_s`` seconds, >= 0)."""
    if not (np.isfinite(context_s) and context_s >= 0):
        raise ConfigError(f"the window context must be a non-negative number of seconds, got {context_s}")
    return int(round(context_s * fps))


def merge_threshold(win: int, ovl: int, context: int = 0) -> int:
    """A last window shorter than this (frames) is merged into the previous one (too short for the encoder).

    With past ``context`` frames, every window's audio is long enough, and a last window is always
    longer than the overlap, so nothing is merged (``ovl + 1``).
    """
    return ovl + 1 if context > 0 else max(ovl + 4, win // 4)


def window_plan(total_frames: int, fps: float, window_s: float, overlap_s: float,
                context_s: float = 0.0) -> list[tuple[int, int]]:
    """Frame ranges [a, b) of overlapping windows (``window_s`` long, ``overlap_s`` shared, in seconds)
    that cover [0, total_frames).

    Window k starts at ``k * (win - ovl)``; a stream can therefore compute window k as soon as it
    knows the audio lasts at least ``(k + 1) * (win - ovl) + merge_threshold(win, ovl, context)``
    frames (then window k is neither the last one nor merged with it): see :mod:`scantalk.stream`.
    """
    win, ovl = window_frames(fps, window_s, overlap_s)
    context = context_frames(fps, context_s)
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
    if len(plan) > 1 and plan[-1][1] - plan[-1][0] < merge_threshold(win, ovl, context):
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


def cross_fade_into(out: np.ndarray, weight: np.ndarray, values: np.ndarray, plan: list[tuple[int, int]],
                    i: int) -> None:
    """Add window ``i`` of ``plan`` ((b - a, ...) ``values``) into ``out[a:b]`` with its cross-fade
    weights, and the weights into ``weight[a:b]``; ``out / weight`` is then the blended result."""
    a, b = plan[i]
    ramp_in = (plan[i - 1][1] - a) if i > 0 else 0
    ramp_out = (b - plan[i + 1][0]) if i + 1 < len(plan) else 0
    w = blend_weights(b - a, ramp_in, ramp_out)
    out[a:b] += values * w.reshape(-1, *([1] * (values.ndim - 1)))
    weight[a:b] += w


def run_windows(
    plan: list[tuple[int, int]],
    fps: float,
    num_samples: int,
    encode: Callable[[int, int, int], np.ndarray],
    decode: Callable[[np.ndarray], np.ndarray],
    *,
    context: int = 0,
    blend: str = "latent",
    progress: Callable[[int, int], None] | None = None,
) -> tuple[np.ndarray, float, float]:
    """Windowed prediction, whichever engine: (T, V, 3) displacements and the audio and decoder seconds.

    Args:
        plan: :func:`window_plan` of the clip (T = its last frame).
        fps: frame rate; num_samples: the clip's samples at 16 kHz.
        encode: ``encode(s0, s1, frames)`` -> (frames, h) float32 audio latent of samples [s0, s1).
        decode: (n, h) latents -> (n, V, 3) float32 displacements.
        context: past frames each window's audio also covers (their latents are dropped).
        blend: one of :data:`scantalk.constants.WINDOW_BLENDS`: "latent" blends the per-frame audio
            latents and decodes each frame once, "output" blends the decoded displacements; with "latent" the frames that no later window reaches are
            decoded after each window (each frame once, in order).
        progress: called as ``progress(done, total)`` after each window.
    """
    if blend not in WINDOW_BLENDS:
        raise ConfigError(f"the window blend must be one of {WINDOW_BLENDS}, got {blend!r}")
    total = plan[-1][1]
    out: np.ndarray | None = None
    latents: np.ndarray | None = None
    weight = np.zeros(total, dtype=np.float32)
    audio_s = decode_s = 0.0
    done = 0  # latent blend: frames before this are decoded

    def decoded(latent: np.ndarray) -> np.ndarray:
        nonlocal out, decode_s
        tc = time.perf_counter()
        disp = np.asarray(decode(latent), dtype=np.float32)
        decode_s += time.perf_counter() - tc
        if out is None:
            out = np.zeros((total, *disp.shape[1:]), dtype=np.float32)
        return disp

    for i, (a, b) in enumerate(plan):
        a0 = max(a - context, 0)
        s0, s1 = window_samples(a0, b, fps, num_samples)
        ta = time.perf_counter()
        latent = np.asarray(encode(s0, s1, b - a0), dtype=np.float32)[a - a0:]
        tb = time.perf_counter()
        audio_s += tb - ta
        if blend == "latent":
            if latents is None:
                latents = np.zeros((total, latent.shape[1]), dtype=np.float32)
            cross_fade_into(latents, weight, latent, plan, i)
            final = plan[i + 1][0] if i + 1 < len(plan) else total  # no later window reaches these frames
            if final > done:  # decode them now: the progress follows the decoding, as a stream does
                disp = decoded(latents[done:final] / weight[done:final, None])
                out[done:final] = disp
                done = final
        else:
            disp = decoded(latent)
            cross_fade_into(out, weight, disp, plan, i)
        if progress is not None:
            progress(i + 1, len(plan))
    if blend == "output":
        out /= weight[:, None, None]
    return out, audio_s, decode_s


def whisper_window_positions(num_samples: int, full: int, short: int | None) -> int:
    """Whisper encoder positions per window for a clip of ``num_samples`` samples at 16 kHz: the full
    window (``full`` positions), or the shorter ``short`` one when it is set and the clip fits in it.

    Raises:
        ConfigError: ``short`` outside [1, full].
    """
    if short is None:
        return int(full)
    short = int(short)
    if not 1 <= short <= full:
        raise ConfigError(f"whisper inference_positions must be in [1, {full}], got {short}")
    return short if num_samples <= short * (SAMPLE_RATE // POSITIONS_PER_S) else int(full)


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
    full = int(enc.max_positions)
    old = enc.inference_positions
    enc.inference_positions = min(full, max(1, int(round(seconds * POSITIONS_PER_S))))
    try:
        yield
    finally:
        enc.inference_positions = old


def minus_rest(decode: Callable[[Any], np.ndarray], rest: np.ndarray | None) -> Callable[[Any], np.ndarray]:
    """``decode`` with the (V, 3) rest displacement subtracted from every frame (unchanged when None)."""
    if rest is None:
        return decode
    return lambda latent: decode(latent) - rest[None]
