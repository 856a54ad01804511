"""`scantalk stream`: a file, raw PCM on stdin; the written animation equals the offline windows."""

from __future__ import annotations

import io
import json
import sys

import numpy as np
import soundfile as sf

from scantalk.cli import main
from scantalk.export import read_npz
from scantalk.geometry.io import write_mesh
from scantalk.pipeline import animate
from tests.support.audio import voiced_tone


def test_stream_file_and_stdin(tmp_path, face, tiny_model_dir, capsys, monkeypatch):  # noqa: F811
    mesh = tmp_path / "face.ply"
    write_mesh(mesh, face)
    wave = voiced_tone(2.5)
    sf.write(tmp_path / "a.wav", wave, 16000, subtype="FLOAT")
    code = main(["stream", str(mesh), str(tmp_path / "a.wav"), "-o", str(tmp_path / "s.npz"), "--model",
                 str(tiny_model_dir), "--no-realtime", "--json", "--raw-out", str(tmp_path / "raw.f32")])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["frames"] == 75 and summary["latency_s"]["max"] >= 0
    # the stream's default windows, given to `scantalk animate`
    assert main(["animate", str(mesh), str(tmp_path / "a.wav"), "-o", str(tmp_path / "ref.npz"), "--model",
                 str(tiny_model_dir), "--window", "0.75", "--overlap", "0.5", "--context", "1", "--blend", "latent",
                 "--encoder-window", "2", "--engine", "torch"]) == 0
    capsys.readouterr()
    ref = read_npz(tmp_path / "ref.npz")
    got = read_npz(tmp_path / "s.npz").vertices
    np.testing.assert_allclose(got, ref.vertices, atol=1e-5)
    other = animate(mesh, tmp_path / "a.wav", model=tiny_model_dir, window_s=0.75, overlap_s=0.5)  # no context, output blend
    motion = float(np.abs(got - face.vertices[None]).max())
    assert float(np.abs(other.vertices - got).max()) > 1e-3 * motion  # the flags mattered (float noise: ~1e-7 m)
    raw = np.fromfile(tmp_path / "raw.f32", dtype="<f4").reshape(got.shape)
    np.testing.assert_array_equal(raw, got)
    pcm = np.clip(np.round(wave * 32767), -32768, 32767).astype("<i2").tobytes()
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(pcm)))
    code = main(["stream", str(mesh), "-", "-o", str(tmp_path / "p.npz"), "--model", str(tiny_model_dir)])
    assert code == 0 and read_npz(tmp_path / "p.npz").vertices.shape == got.shape


def test_stream_needs_one_source(tmp_path, face, capsys):  # noqa: F811
    mesh = tmp_path / "face.ply"
    write_mesh(mesh, face)
    assert main(["stream", str(mesh), "-o", str(tmp_path / "x.npz")]) == 1
    assert "exactly one audio source" in capsys.readouterr().err
