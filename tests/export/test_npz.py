"""The .npz contract format: plain arrays, loadable with allow_pickle=False."""

from __future__ import annotations

import numpy as np
import pytest

from scantalk.errors import ExportError
from scantalk.export import write_animation
from scantalk.export.npz import read_npz
from tests.support.animations import make_animation, talking_sphere


def test_npz_contract(tmp_path):
    v, f = talking_sphere(7)
    wav = tmp_path / "speech.wav"
    wav.write_bytes(b"RIFF")
    out = tmp_path / "anim.npz"
    write_animation(out, make_animation(v.astype(np.float64), f.astype(np.int32), 30, audio_path=wav))
    with np.load(out, allow_pickle=False) as d:
        assert set(d.files) == {"vertices", "faces", "fps", "audio_path"}
        assert d["vertices"].dtype == np.float32 and d["vertices"].shape == v.shape
        np.testing.assert_array_equal(d["vertices"], v)
        assert d["faces"].dtype == np.int64
        np.testing.assert_array_equal(d["faces"], f)
        assert float(d["fps"]) == 30.0
        assert str(d["audio_path"]) == str(wav)


def test_npz_with_waveform_and_compression(tmp_path):
    v, f = talking_sphere(3)
    wave = np.linspace(-0.5, 0.5, 1600, dtype=np.float32)
    write_animation(tmp_path / "a.npz", make_animation(v, f, 24, audio=(wave, 16000)), compress=True)
    back = read_npz(tmp_path / "a.npz")
    np.testing.assert_array_equal(back.audio, wave)
    assert back.sample_rate == 16000 and back.audio_path is None and back.fps == 24.0


def test_npz_point_cloud(tmp_path):
    v, _ = talking_sphere(2)
    write_animation(tmp_path / "p.npz", make_animation(v, None, 30))
    assert read_npz(tmp_path / "p.npz").faces is None


def test_read_npz_errors(tmp_path):
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ExportError, match="not a readable"):
        read_npz(tmp_path / "bad.npz")
    np.savez(tmp_path / "partial.npz", vertices=np.zeros((1, 2, 3), np.float32))
    with pytest.raises(ExportError, match="missing key 'faces'"):
        read_npz(tmp_path / "partial.npz")


def test_bad_waveform(tmp_path):
    v, f = talking_sphere(2)
    with pytest.raises(ExportError, match="NaN"):
        write_animation(tmp_path / "a.npz", make_animation(v, f, 30, audio=(np.full(10, np.nan), 16000)))
    with pytest.raises(ExportError, match="sample rate"):
        write_animation(tmp_path / "a.npz", make_animation(v, f, 30, audio=(np.zeros(10), 0)))
