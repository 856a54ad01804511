"""Decode speech audio into what every scantalk model consumes: 16 kHz mono float32 in [-1, 1].

* Files: wav / flac / ogg (Vorbis, Opus) / mp3 and everything else libsndfile reads are decoded by
  ``soundfile``; whatever libsndfile cannot read (m4a/aac, mp4/mkv sound tracks, webm, old mp3
  builds ...) falls back to PyAV (FFmpeg) when the optional ``av`` package is installed.
* Any sample rate and channel count: channels are downmixed by their mean, then the signal is
  resampled with ``soxr`` (quality "HQ").
* Integer PCM is scaled to [-1, 1]; float files whose peak exceeds 1 are scaled down by their peak.
* Missing, corrupt, empty, zero-length, NaN/inf audio raises :class:`~scantalk.errors.AudioError`
  naming the file.

The encoders' own normalisation (HuBERT / wav2vec2: zero mean, unit variance per utterance) is
:func:`zero_mean_unit_variance`; it is NOT applied by :func:`load_audio`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from scantalk.constants import SAMPLE_RATE
from scantalk.errors import AudioError

__all__ = [
    "load_audio",
    "load_audio_array",
    "audio_duration",
    "zero_mean_unit_variance",
]

log = logging.getLogger(__name__)

def _to_float(samples: np.ndarray, name: str) -> np.ndarray:
    """Integer PCM -> float64 in [-1, 1]; float input -> float64 unchanged."""
    a = np.asarray(samples)
    if a.dtype == np.bool_ or a.dtype.kind not in "iuf":
        raise AudioError(f"{name}: audio samples must be numeric, got dtype {a.dtype}")
    if a.dtype.kind == "u":
        half = float(2 ** (8 * a.dtype.itemsize - 1))
        return (a.astype(np.float64) - half) / half
    if a.dtype.kind == "i":
        return a.astype(np.float64) / float(2 ** (8 * a.dtype.itemsize - 1))
    return a.astype(np.float64, copy=False)


def _downmix(a: np.ndarray, name: str) -> np.ndarray:
    """(N,), (N, C) or (C, N) with C <= 16 -> (N,) by the mean over channels."""
    if a.ndim == 1:
        return a
    if a.ndim != 2:
        raise AudioError(f"{name}: audio must be (N,) or (N, channels), got shape {a.shape}")
    if a.shape[1] <= 16 and (a.shape[0] > a.shape[1] or a.shape[0] > 16):
        return a.mean(axis=1)
    if a.shape[0] <= 16:
        return a.mean(axis=0)
    raise AudioError(f"{name}: cannot tell samples from channels in an audio array of shape {a.shape}")


def load_audio_array(
    samples: np.ndarray,
    sample_rate: float,
    target_sample_rate: int = SAMPLE_RATE,
    *,
    name: str = "<array>",
) -> np.ndarray:
    """In-memory audio -> (N,) float32 mono in [-1, 1] at ``target_sample_rate`` Hz.

    Args:
        samples: (N,), (N, C) or (C, N) samples; integer PCM (int16, int32, uint8 ...) or float.
        sample_rate: rate of ``samples`` in Hz (any positive value).
        target_sample_rate: output rate in Hz (16 kHz for every scantalk encoder).
        name: label used in error messages (e.g. the file the samples came from).

    Raises:
        AudioError: empty, NaN/inf or non-numeric samples, or a non-positive sample rate.
    """
    if not np.isfinite(sample_rate) or sample_rate <= 0:
        raise AudioError(f"{name}: invalid sample rate {sample_rate!r}")
    if target_sample_rate <= 0:
        raise AudioError(f"{name}: invalid target sample rate {target_sample_rate!r}")
    a = _downmix(_to_float(samples, name), name)
    if a.size == 0:
        raise AudioError(f"{name}: the audio is empty (zero samples)")
    if not np.all(np.isfinite(a)):
        bad = int(np.count_nonzero(~np.isfinite(a)))
        raise AudioError(f"{name}: the audio contains {bad} NaN or infinite samples")
    peak = float(np.max(np.abs(a)))
    if peak > 1.0:
        log.warning("%s: peak %.3f exceeds 1; scaling the audio down by its peak", name, peak)
        a = a / peak
    elif peak == 0.0:
        log.warning("%s: the audio is silent (all samples are zero)", name)
    if int(round(sample_rate)) != int(target_sample_rate) or float(sample_rate) != float(int(sample_rate)):
        import soxr

        a = soxr.resample(a, float(sample_rate), float(target_sample_rate), quality="HQ")
        if a.size == 0:
            raise AudioError(
                f"{name}: the audio is too short to resample ({samples.shape} samples at {sample_rate} Hz)"
            )
    out = np.clip(a, -1.0, 1.0).astype(np.float32)
    return np.ascontiguousarray(out)


def _decode_soundfile(path: Path) -> tuple[np.ndarray, int]:
    import soundfile as sf

    data, rate = sf.read(str(path), dtype="float32", always_2d=True)
    return data, int(rate)


def _decode_pyav(path: Path) -> tuple[np.ndarray, int]:
    import av  # optional dependency (scantalk[dev] / pip install av)

    with av.open(str(path)) as container:
        streams = [s for s in container.streams if s.type == "audio"]
        if not streams:
            raise AudioError(f"{path}: the file has no audio stream")
        stream = streams[0]
        resampler = av.AudioResampler(format="fltp", layout="mono")
        chunks: list[np.ndarray] = []
        rate = None
        for frame in container.decode(stream):
            rate = rate or frame.sample_rate
            for out in resampler.resample(frame):
                chunks.append(out.to_ndarray().reshape(-1))
        for out in resampler.resample(None):
            chunks.append(out.to_ndarray().reshape(-1))
    if rate is None or not chunks:
        raise AudioError(f"{path}: the audio stream has no samples")
    return np.concatenate(chunks).astype(np.float32), int(rate)


def _decode(path: Path) -> tuple[np.ndarray, int]:
    """Decode a file to (samples (N,) or (N, C) float32, rate), soundfile first, then PyAV."""
    try:
        return _decode_soundfile(path)
    except AudioError:
        raise
    except Exception as sf_exc:  # libsndfile cannot read it: try FFmpeg
        try:
            import av  # noqa: F401
        except ImportError:
            raise AudioError(
                f"{path}: cannot decode the audio ({sf_exc}); install PyAV (`pip install av`) for formats "
                "libsndfile does not read, or convert the file to wav/flac"
            ) from sf_exc
        try:
            return _decode_pyav(path)
        except AudioError:
            raise
        except Exception as av_exc:
            raise AudioError(
                f"{path}: cannot decode the audio: it is corrupt or not audio "
                f"(soundfile: {sf_exc}; PyAV: {av_exc})"
            ) from av_exc


def load_audio(path: str | Path, sample_rate: int = SAMPLE_RATE) -> np.ndarray:
    """Read an audio file as (N,) float32 mono in [-1, 1] at ``sample_rate`` Hz (16 kHz default).

    Raises:
        AudioError: naming the file, when it is missing, a directory, corrupt, empty, zero-length
            or contains NaN/inf samples.
    """
    p = Path(path)
    if not p.exists():
        raise AudioError(f"{p}: no such audio file")
    if p.is_dir():
        raise AudioError(f"{p}: is a directory, not an audio file")
    if p.stat().st_size == 0:
        raise AudioError(f"{p}: the audio file is empty (0 bytes)")
    data, rate = _decode(p)
    if data.size == 0:
        raise AudioError(f"{p}: the audio has zero length")
    return load_audio_array(data, rate, sample_rate, name=str(p))


def audio_duration(path: str | Path) -> float:
    """Duration in seconds read from the file header (no decoding where libsndfile can read it).

    Raises:
        AudioError: missing or unreadable file.
    """
    p = Path(path)
    if not p.is_file():
        raise AudioError(f"{p}: no such audio file")
    try:
        import soundfile as sf

        info = sf.info(str(p))
        if info.frames > 0 and info.samplerate > 0:
            return float(info.frames) / float(info.samplerate)
    except Exception:  # not readable by libsndfile: decode fully
        pass
    return float(load_audio(p).shape[0]) / SAMPLE_RATE


def zero_mean_unit_variance(waveform: np.ndarray, eps: float = 1e-7) -> np.ndarray:
    """HuBERT / wav2vec2 input normalisation: (x - mean) / sqrt(var + eps) over the last axis, float32.

    Same formula as ``transformers.Wav2Vec2FeatureExtractor(do_normalize=True)``.
    """
    x = np.asarray(waveform, dtype=np.float64)
    mean = x.mean(axis=-1, keepdims=True)
    var = x.var(axis=-1, keepdims=True)
    return ((x - mean) / np.sqrt(var + eps)).astype(np.float32)
