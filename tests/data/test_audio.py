"""Audio decoding: any format, rate and channel count -> 16 kHz mono float32 in [-1, 1]."""

from __future__ import annotations

import numpy as np
import pytest
import soundfile as sf

from scantalk.data.audio import (
    audio_duration,
    load_audio,
    load_audio_array,
    zero_mean_unit_variance,
)
from scantalk.errors import AudioError


def _tone(rate: int, seconds: float = 0.5, freq: float = 440.0, amp: float = 0.5) -> np.ndarray:
    t = np.arange(int(round(rate * seconds))) / rate
    return (amp * np.sin(2 * np.pi * freq * t)).astype(np.float32)


def _dominant_freq(x: np.ndarray, rate: int = 16000) -> float:
    spec = np.abs(np.fft.rfft(x * np.hanning(x.size)))
    return float(np.fft.rfftfreq(x.size, 1.0 / rate)[np.argmax(spec)])


@pytest.mark.parametrize("rate", [8000, 16000, 22050, 44100, 48000, 96000])
def test_any_rate_is_resampled_to_16k_keeping_pitch_and_length(tmp_path, rate):
    path = tmp_path / f"tone_{rate}.wav"
    sf.write(path, _tone(rate), rate, subtype="PCM_16")
    x = load_audio(path)
    assert x.dtype == np.float32 and x.ndim == 1
    assert abs(x.size - 8000) <= 2  # 0.5 s at 16 kHz
    assert abs(_dominant_freq(x) - 440.0) < 5.0
    assert 0.45 < np.max(np.abs(x)) <= 0.52


def test_stereo_is_downmixed_by_mean(tmp_path):
    left = _tone(16000, amp=0.6)
    right = np.zeros_like(left)
    sf.write(tmp_path / "stereo.wav", np.stack([left, right], axis=1), 16000, subtype="FLOAT")
    x = load_audio(tmp_path / "stereo.wav")
    np.testing.assert_allclose(x, 0.5 * left, atol=1e-6)


def test_24bit_and_32bit_pcm_are_scaled_to_unit_range(tmp_path):
    sig = _tone(48000, amp=0.9)
    for subtype in ("PCM_24", "PCM_32"):
        p = tmp_path / f"s_{subtype}.wav"
        sf.write(p, sig, 48000, subtype=subtype)
        x = load_audio(p)
        assert 0.85 < np.max(np.abs(x)) <= 1.0, subtype


@pytest.mark.parametrize("ext,fmt", [("flac", "FLAC"), ("ogg", "OGG"), ("mp3", "MP3")])
def test_compressed_formats_decode(tmp_path, ext, fmt):
    p = tmp_path / f"tone.{ext}"
    sf.write(p, _tone(44100, seconds=1.0), 44100, format=fmt)
    x = load_audio(p)
    assert abs(x.size - 16000) < 16000 * 0.1  # codecs may pad a few ms
    assert abs(_dominant_freq(x) - 440.0) < 5.0


def test_pyav_fallback_decodes_what_libsndfile_cannot(tmp_path):
    av = pytest.importorskip("av")
    p = tmp_path / "tone.m4a"
    sig = _tone(22050, seconds=1.0)
    with av.open(str(p), "w") as out:
        stream = out.add_stream("aac", rate=22050, layout="mono")
        frame = av.AudioFrame.from_ndarray(sig[None, :], format="fltp", layout="mono")
        frame.sample_rate = 22050
        for pkt in stream.encode(frame):
            out.mux(pkt)
        for pkt in stream.encode(None):
            out.mux(pkt)
    with pytest.raises(Exception):
        sf.read(p)  # libsndfile really cannot read it
    x = load_audio(p)
    assert abs(x.size - 16000) < 2000
    assert abs(_dominant_freq(x) - 440.0) < 10.0


def test_missing_empty_corrupt_and_nan_audio_raise_audio_error_naming_the_file(tmp_path):
    with pytest.raises(AudioError, match="missing.wav"):
        load_audio(tmp_path / "missing.wav")
    (tmp_path / "empty.wav").write_bytes(b"")
    with pytest.raises(AudioError, match="empty.wav"):
        load_audio(tmp_path / "empty.wav")
    (tmp_path / "junk.wav").write_bytes(b"RIFF\x00\x00this is not audio at all" * 10)
    with pytest.raises(AudioError, match="junk.wav"):
        load_audio(tmp_path / "junk.wav")
    sf.write(tmp_path / "zero.wav", np.zeros(0, np.float32), 16000)
    with pytest.raises(AudioError, match="zero.wav"):
        load_audio(tmp_path / "zero.wav")
    bad = _tone(16000)
    bad[100] = np.nan
    sf.write(tmp_path / "nan.wav", bad, 16000, subtype="FLOAT")
    with pytest.raises(AudioError, match="nan.wav.*NaN"):
        load_audio(tmp_path / "nan.wav")


def test_array_input_int16_and_channel_layouts():
    sig = (_tone(8000) * 32767).astype(np.int16)
    a = load_audio_array(sig, 8000)
    assert a.dtype == np.float32 and abs(a.size - 8000) <= 2
    assert 0.45 < np.max(np.abs(a)) < 0.52
    two = np.stack([sig, sig])  # (C, N)
    np.testing.assert_allclose(load_audio_array(two, 8000), a, atol=1e-6)
    np.testing.assert_allclose(load_audio_array(two.T, 8000), a, atol=1e-6)
    with pytest.raises(AudioError):
        load_audio_array(np.zeros(0), 16000)
    with pytest.raises(AudioError):
        load_audio_array(sig, 0)


def test_float_audio_above_unit_peak_is_scaled_into_range():
    x = load_audio_array(np.array([0.0, 2.0, -4.0, 1.0], np.float32), 16000)
    assert np.max(np.abs(x)) == pytest.approx(1.0)
    np.testing.assert_allclose(x, [0.0, 0.5, -1.0, 0.25])


def test_zero_mean_unit_variance():
    x = zero_mean_unit_variance(_tone(16000) + 0.3)
    assert abs(float(x.mean())) < 1e-5 and abs(float(x.std()) - 1.0) < 1e-4


def test_duration_from_header(tmp_path):
    sf.write(tmp_path / "d.wav", _tone(22050, seconds=1.5), 22050)
    assert audio_duration(tmp_path / "d.wav") == pytest.approx(1.5, abs=1e-3)


@pytest.mark.shared
@pytest.mark.parametrize(
    "name,seconds",
    [
        ("voca_test_sentence.wav", 5.1),
        ("meshtalk_example_sentence.wav", 4.2),  # 48 kHz 24-bit
        ("scantalk_photo.wav", 4.0),  # 48 kHz stereo
        ("vocaset_FaceTalk_170725_00137_TA_sentence01.wav", 3.4),
        ("librispeech_198-209-0000.ogg", 13.9),
        ("librispeech_3436-172162-0000.ogg", 16.8),
        ("librispeech_5703-47212-0000.ogg", 14.8),
    ],
)
def test_shared_audio_clips_decode(shared_file, name, seconds):
    x = load_audio(shared_file(f"data/audio/{name}"))
    assert x.dtype == np.float32 and x.ndim == 1
    assert abs(x.size / 16000 - seconds) < 0.1
    assert 0.01 < float(np.sqrt(np.mean(x.astype(np.float64) ** 2))) < 1.0  # speech, not silence
    assert np.max(np.abs(x)) <= 1.0
