"""The Slaney mel filter bank of Whisper's front end (numpy only: shared by the torch and numpy engines)."""

from __future__ import annotations

import functools
import math

import numpy as np

from scantalk.constants import SAMPLE_RATE

__all__ = ["mel_filter_bank"]


@functools.lru_cache(maxsize=8)
def mel_filter_bank(n_mels: int = 80, n_fft: int = 400, sample_rate: int = SAMPLE_RATE) -> np.ndarray:
    """Slaney-style mel filter bank as Whisper/librosa: (n_mels, n_fft // 2 + 1) float32, read-only.

    Triangles on the Slaney mel scale (linear below 1 kHz, logarithmic above) from 0 Hz to Nyquist,
    each scaled to unit area (``2 / (f_right - f_left)``).
    """
    n_freq = n_fft // 2 + 1
    fft_freqs = np.linspace(0.0, sample_rate / 2.0, n_freq)

    f_sp, min_log_hz = 200.0 / 3.0, 1000.0
    min_log_mel = min_log_hz / f_sp
    logstep = math.log(6.4) / 27.0

    def hz_to_mel(f: np.ndarray) -> np.ndarray:
        f = np.asarray(f, dtype=np.float64)
        return np.where(f >= min_log_hz, min_log_mel + np.log(np.maximum(f, 1e-10) / min_log_hz) / logstep, f / f_sp)

    def mel_to_hz(m: np.ndarray) -> np.ndarray:
        return np.where(m >= min_log_mel, min_log_hz * np.exp(logstep * (m - min_log_mel)), f_sp * m)

    mels = np.linspace(hz_to_mel(np.array(0.0)), hz_to_mel(np.array(sample_rate / 2.0)), n_mels + 2)
    hz = mel_to_hz(mels)  # (n_mels + 2,)
    fdiff = np.diff(hz)  # (n_mels + 1,)
    ramps = hz[:, None] - fft_freqs[None, :]  # (n_mels + 2, n_freq)
    lower = -ramps[:-2] / fdiff[:-1, None]
    upper = ramps[2:] / fdiff[1:, None]
    weights = np.maximum(0.0, np.minimum(lower, upper))
    weights *= (2.0 / (hz[2:] - hz[:-2]))[:, None]
    out = weights.astype(np.float32)
    out.setflags(write=False)
    return out
