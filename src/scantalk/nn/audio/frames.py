"""The shared frame arithmetic of every speech encoder: 50 Hz frame counts, input checks,
per-utterance normalisation and the resampling of native frames to the mesh frame rate."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from scantalk.constants import MIN_SAMPLES, SAMPLE_RATE
from scantalk.errors import AudioError

__all__ = [
    "HUBERT_CONV_KERNELS",
    "HUBERT_CONV_STRIDES",
    "NORM_EPS",
    "WHISPER_HOP",
    "check_inputs",
    "cnn_output_length",
    "interpolate_frames",
    "normalize_waveform",
    "whisper_output_length",
]

#: HuBERT's CNN (kernels 10,3,3,3,3,2,2; strides 5,2,2,2,2,2,2): receptive field 400 samples, hop 320.
HUBERT_CONV_KERNELS = (10, 3, 3, 3, 3, 2, 2)
HUBERT_CONV_STRIDES = (5, 2, 2, 2, 2, 2, 2)
NORM_EPS = 1e-7
#: Samples per Whisper output frame (mel hop 160 x conv2 stride 2): 50 Hz at 16 kHz.
WHISPER_HOP = 320

def cnn_output_length(
    num_samples: int,
    kernels: tuple[int, ...] = HUBERT_CONV_KERNELS,
    strides: tuple[int, ...] = HUBERT_CONV_STRIDES,
) -> int:
    """Frames out of a stack of valid (unpadded) convolutions: ``L <- (L - k) // s + 1`` per layer.

    With HuBERT's stack this is the 50 Hz frame count n50 (0 when ``num_samples < 400``).
    """
    length = int(num_samples)
    for k, s in zip(kernels, strides):
        if length < k:
            return 0
        length = (length - k) // s + 1
    return length


def normalize_waveform(x: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Zero-mean unit-variance per utterance along the last axis: ``(x - mean) / sqrt(var + 1e-7)``.

    Same rule as transformers' Wav2Vec2FeatureExtractor (population variance); float32 in and out
    for numpy input of any float dtype; torch input keeps its dtype. Silence gives zeros, not NaN.
    """
    if isinstance(x, torch.Tensor):
        mean = x.mean(dim=-1, keepdim=True)
        var = x.var(dim=-1, keepdim=True, unbiased=False)
        return (x - mean) / torch.sqrt(var + NORM_EPS)
    a = np.asarray(x, dtype=np.float32)
    return ((a - a.mean(axis=-1, keepdims=True)) / np.sqrt(a.var(axis=-1, keepdims=True) + NORM_EPS)).astype(np.float32)


def interpolate_frames(frames: torch.Tensor, num_frames: int) -> torch.Tensor:
    """Linear resampling along time with ``align_corners=True`` (ScanTalk's fps alignment).

    Args:
        frames: (B, C, L) features at their native rate (float32).
        num_frames: target length T >= 1.

    Returns:
        (B, C, T). First and last frames are kept exactly; this is
        ``F.interpolate(mode="linear", align_corners=True)``, what the reference computes.
    """
    if frames.shape[-1] == num_frames:
        return frames
    return F.interpolate(frames, size=int(num_frames), mode="linear", align_corners=True)



def whisper_output_length(num_samples: int) -> int:
    """Valid 50 Hz Whisper encoder frames of ``num_samples`` real samples: ``ceil(N / 320)``."""
    return -(-int(num_samples) // WHISPER_HOP)


def check_inputs(waveform: Any, num_frames: Any) -> torch.Tensor:
    """Validate a (B, N) waveform and a frame count; return the waveform as a float tensor."""
    if isinstance(waveform, np.ndarray):
        waveform = torch.from_numpy(waveform)
    if not isinstance(waveform, torch.Tensor):
        raise AudioError(f"waveform must be a torch.Tensor or numpy array of shape (B, N), got {type(waveform).__name__}")
    if waveform.ndim != 2:
        hint = " (add a batch dimension: waveform[None])" if waveform.ndim == 1 else ""
        raise AudioError(f"waveform must have shape (B, N) (batch, samples at 16 kHz), got {tuple(waveform.shape)}{hint}")
    if not waveform.is_floating_point():
        raise AudioError(
            f"waveform must be floating point in [-1, 1], got {waveform.dtype} (integer PCM must be scaled, e.g. / 32768)"
        )
    b, n = waveform.shape
    if b < 1:
        raise AudioError("waveform batch is empty (B = 0)")
    if n < MIN_SAMPLES:
        raise AudioError(
            f"audio of {n} samples ({n / SAMPLE_RATE * 1000:.1f} ms at 16 kHz) is shorter than one frame: "
            f"at least {MIN_SAMPLES} samples (25 ms) are needed"
        )
    if not bool(torch.isfinite(waveform).all()):
        bad = int((~torch.isfinite(waveform)).sum())
        raise AudioError(f"waveform contains {bad} NaN or infinite samples")
    if isinstance(num_frames, bool) or not isinstance(num_frames, (int, np.integer)) or int(num_frames) < 1:
        raise AudioError(f"num_frames must be a positive integer, got {num_frames!r}")
    return waveform

