"""Speech-like test signals (16 kHz unless given): no recordings needed."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scantalk.constants import SAMPLE_RATE
from scantalk.data.tts import Voice, espeak_available, synthesize

#: skip marker for tests that synthesise speech with espeak-ng
needs_espeak = pytest.mark.skipif(not espeak_available(), reason="needs espeak-ng (apt-get install espeak-ng)")


def espeak_speech(text: str, voice: str = "en-us") -> np.ndarray:
    """(N,) float32 speech at 16 kHz synthesised by espeak-ng (use with :data:`needs_espeak`)."""
    return synthesize(text, Voice(voice), sample_rate=SAMPLE_RATE).audio.astype(np.float32)


def speechlike(num_samples: int, seed: int = 0) -> torch.Tensor:
    """(N,) float32 amplitude-modulated noise at 16 kHz (a stand-in for speech)."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(num_samples) / float(SAMPLE_RATE)
    env = 0.5 * (1 + torch.sin(2 * np.pi * 3.0 * t))
    return (0.3 * env * torch.randn(num_samples, generator=g)).float()


def harmonic_speech(n: int, batch: int = 1, seed: int = 0) -> torch.Tensor:
    """(batch, n) float32 at 16 kHz: a harmonic signal with a moving pitch and syllable-rate envelope, plus noise."""
    g = np.random.default_rng(seed)
    t = np.arange(n) / 16000.0
    out = []
    for b in range(batch):
        f0 = 120 + 30 * np.sin(2 * np.pi * 0.7 * t + b)
        phase = 2 * np.pi * np.cumsum(f0) / 16000.0
        sig = sum(np.sin(k * phase) / k for k in range(1, 6))
        env = 0.5 + 0.5 * np.sin(2 * np.pi * 4 * t + b) ** 2
        out.append(0.1 * env * sig + 0.005 * g.standard_normal(n))
    return torch.tensor(np.stack(out), dtype=torch.float32)


def voiced_tone(seconds: float, sr: int = 16000, channels: int = 1) -> np.ndarray:
    """(N,) or (N, C) float32: a 180 Hz tone with a 900 Hz shimmer and a 3 Hz syllable envelope."""
    t = np.arange(int(seconds * sr)) / sr
    env = 0.5 + 0.5 * np.sin(2 * np.pi * 3.0 * t)
    x = 0.3 * env * np.sin(2 * np.pi * 180.0 * t) * (1 + 0.3 * np.sin(2 * np.pi * 900 * t))
    x = x.astype(np.float32)
    return np.stack([x] * channels, axis=1) if channels > 1 else x


def noisy_tone(seconds: float, rate: int, seed: int, channels: int = 1) -> np.ndarray:
    """(N,) or (N, C) float32: a 220 Hz tone plus a little noise (dataset fixtures)."""
    rng = np.random.default_rng(seed)
    n = int(round(seconds * rate))
    x = 0.3 * np.sin(2 * np.pi * 220 * np.arange(n) / rate) + 0.01 * rng.standard_normal(n)
    x = x.astype(np.float32)
    return np.stack([x] * channels, 1) if channels > 1 else x
