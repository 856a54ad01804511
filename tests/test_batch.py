"""Batch animation: many clips, one model and one mesh preparation."""

from __future__ import annotations

import numpy as np
import pytest
import soundfile as sf

from scantalk import batch
from scantalk.cli import main
from scantalk.errors import ConfigError
from scantalk.export import read_npz
from scantalk.geometry.io import write_mesh
from scantalk.pipeline import animate
from tests.support.audio import voiced_tone


def test_batch_folder_matches_single_runs(tmp_path, face, tiny_model_dir, monkeypatch):  # noqa: F811
    clips = tmp_path / "clips"
    clips.mkdir()
    for i, sec in enumerate([0.7, 1.2, 0.5]):
        sf.write(clips / f"c{i}.wav", voiced_tone(sec) * (1 + i), 16000)
    (clips / "notes.txt").write_text("not audio")
    out = tmp_path / "out"
    out.mkdir()
    calls = []
    real = batch.resolve_model
    monkeypatch.setattr(batch, "resolve_model", lambda *a, **k: calls.append(1) or real(*a, **k))
    res = batch.animate_batch(face, batch.audio_files(clips), out, model=tiny_model_dir)
    assert calls == [1]  # the model is loaded once
    assert [p.name for p in res.written] == ["c0.npz", "c1.npz", "c2.npz"] and not res.failed
    single = animate(face, clips / "c1.wav", model=tiny_model_dir)
    np.testing.assert_allclose(read_npz(out / "c1.npz").vertices, single.vertices, atol=1e-6)
    # again without --overwrite: every clip fails clearly, nothing is replaced
    res2 = batch.animate_batch(face, batch.audio_files(clips), out, model=tiny_model_dir)
    assert not res2.written and all("already exists" in e for e in res2.failed.values())


def test_batch_list_file_and_bad_clip_via_cli(tmp_path, face, tiny_model_dir, capsys):  # noqa: F811
    mesh = tmp_path / "face.ply"
    write_mesh(mesh, face)
    sf.write(tmp_path / "a.wav", voiced_tone(0.6), 16000)
    (tmp_path / "broken.wav").write_bytes(b"RIFF nonsense")
    (tmp_path / "list.txt").write_text("a.wav\n# a comment\nbroken.wav\n")
    out = tmp_path / "out"
    out.mkdir()
    code = main(["animate", str(mesh), "--batch", str(tmp_path / "list.txt"), "-o", str(out),
                 "--model", str(tiny_model_dir), "--threads", "1", "-q"])
    err = capsys.readouterr().err
    assert code == 1 and (out / "a.npz").is_file() and not (out / "broken.npz").exists()
    assert "broken.wav" in err


def test_batch_input_errors(tmp_path):
    with pytest.raises(ConfigError, match="no audio files"):
        batch.audio_files(tmp_path)
    with pytest.raises(ConfigError, match="no such folder or list file"):
        batch.audio_files(tmp_path / "missing")


def test_batch_passes_every_alignment_option_to_the_one_face_preparation(tmp_path, face, tiny_model_dir,
                                                                          monkeypatch):  # noqa: F811
    sf.write(tmp_path / "c.wav", voiced_tone(0.5), 16000)
    seen = {}
    real = batch.prepare_face
    monkeypatch.setattr(batch, "prepare_face", lambda mesh, **k: seen.update(k) or real(mesh, **k))
    lm = np.arange(68)  # vertex ids; the tiny procedural face has more than 68 vertices
    batch.animate_batch(face, [tmp_path / "c.wav"], tmp_path, model=tiny_model_dir, landmarks=lm, units="m")
    assert seen["landmarks"] is lm and seen["units"] == "m"  # once silently dropped (landmarks)
