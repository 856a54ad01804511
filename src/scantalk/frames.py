"""The one frame-count rule: how many animation frames a stretch of audio gives.

No heavy imports, so every layer (synthetic data, inference, evaluation) can use it.
"""

from __future__ import annotations

import math

from scantalk.constants import MIN_SAMPLES, SAMPLE_RATE
from scantalk.errors import AudioError, ConfigError


def _checked_fps(fps: object) -> float:
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(float(fps)) or fps <= 0:
        raise ConfigError(f"fps must be a positive number, got {fps!r}")
    return float(fps)


def frames_for_duration(seconds: float, fps: float) -> int:
    """Frames of an animation lasting ``seconds`` at ``fps``: round(seconds * fps), at least 1.

    Raises:
        ConfigError: fps is not a positive finite number.
    """
    return max(int(round(float(seconds) * _checked_fps(fps))), 1)


def num_frames(num_samples: int, fps: float, sample_rate: int = SAMPLE_RATE) -> int:
    """Frames of an animation driven by ``num_samples`` of audio at ``sample_rate`` Hz: round(seconds * fps).

    The animation lasts as long as the audio (ScanTalk's published ``predict`` used
    ``int(n50 / 50 * fps)``, which drops up to a frame and a CNN hop).

    Raises:
        ConfigError: fps is not a positive finite number.
        AudioError: the audio is shorter than the speech encoders' receptive field (25 ms) or
            than half a frame.
    """
    seconds = int(num_samples) / float(sample_rate)
    frames = int(round(seconds * _checked_fps(fps)))
    if frames < 1 or seconds < MIN_SAMPLES / SAMPLE_RATE:
        raise AudioError(f"the audio is too short ({seconds * 1000:.0f} ms) for one frame at {fps:g} fps")
    return frames
