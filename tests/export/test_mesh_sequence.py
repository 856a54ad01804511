"""OBJ / PLY sequences read back frame by frame with trimesh (an independent reader)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from scantalk.errors import ExportError
from scantalk.export import write_animation
from tests.support.animations import make_animation, talking_sphere


@pytest.fixture(scope="module")
def anim():
    return talking_sphere(5)


def load(path):
    mesh = trimesh.load(path, process=False, maintain_order=True)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


@pytest.mark.parametrize("fmt,ascii", [("obj", False), ("ply", False), ("ply", True)])
def test_folder_sequence_round_trip(tmp_path, anim, fmt, ascii):
    v, f = anim
    wav = tmp_path / "speech.wav"
    wav.write_bytes(b"RIFF")
    out = tmp_path / "frames"
    res = write_animation(out, make_animation(v, f, 25, audio_path=wav), format=fmt, ascii=ascii)
    assert [p.name for p in res.files] == [f"frame_{i:04d}.{fmt}" for i in range(5)]
    for i, p in enumerate(res.files):
        verts, faces = load(p)
        tol = 1e-6 if fmt == "obj" or ascii else 0.0
        np.testing.assert_allclose(verts, v[i], atol=tol, rtol=0)
        np.testing.assert_array_equal(faces, f)
    meta = json.loads((out / "sequence.json").read_text())
    assert meta["fps"] == 25 and meta["frames"] == 5 and meta["pattern"] == f"frame_%04d.{fmt}"
    assert meta["audio"] == "../speech.wav"


def test_binary_ply_is_exact_and_little_endian(tmp_path, anim):
    v, f = anim
    res = write_animation(tmp_path / "m_%02d.ply", make_animation(v, f, 30))
    data = res.files[2].read_bytes()
    assert b"format binary_little_endian 1.0" in data[:200]
    header_end = data.index(b"end_header\n") + len(b"end_header\n")
    body = np.frombuffer(data, "<f4", count=v.shape[1] * 3, offset=header_end)
    np.testing.assert_array_equal(body.reshape(-1, 3), v[2])


def test_pattern_into_existing_folder(tmp_path, anim):
    v, f = anim
    (tmp_path / "keep.txt").write_text("mine")
    res = write_animation(tmp_path / "f_%03d.obj", make_animation(v, f, 30), start_number=1)
    assert [p.name for p in res.files] == [f"f_{i:03d}.obj" for i in range(1, 6)]
    assert (tmp_path / "keep.txt").read_text() == "mine"
    verts, _ = load(res.files[-1])
    np.testing.assert_allclose(verts, v[-1], atol=1e-6)
    with pytest.raises(ExportError, match="already exists"):
        write_animation(tmp_path / "f_%03d.obj", make_animation(v, f, 30), start_number=5)


def test_obj_precision_option(tmp_path, anim):
    v, f = anim
    res = write_animation(tmp_path / "lo", make_animation(v, f, 30), format="obj", precision=3)
    verts, _ = load(res.files[0])
    assert np.abs(verts - v[0]).max() < 1e-3
    assert np.abs(verts - v[0]).max() > 1e-7  # really rounded


def test_point_cloud_ply_sequence(tmp_path, anim):
    v, _ = anim
    res = write_animation(tmp_path / "pts", make_animation(v, None, 30), format="ply")
    pc = trimesh.load(res.files[1], process=False)
    np.testing.assert_array_equal(np.asarray(pc.vertices), v[1])


def test_existing_empty_folder_is_used(tmp_path, anim):
    (tmp_path / "frames").mkdir()
    res = write_animation(tmp_path / "frames", make_animation(*anim, 30), format="ply")
    assert len(res.files) == 5 and all(p.exists() for p in res.files)


def test_overwrite_replaces_folder_contents(tmp_path, anim):
    v, f = anim
    write_animation(tmp_path / "frames", make_animation(v, f, 30), format="ply")
    res = write_animation(tmp_path / "frames", make_animation(v[:2], f, 30), format="ply", overwrite=True)
    names = sorted(p.name for p in (tmp_path / "frames").iterdir())
    assert names == ["frame_0000.ply", "frame_0001.ply", "sequence.json"]
    np.testing.assert_array_equal(load(res.files[1])[0], v[1])


def test_bad_patterns(tmp_path, anim):
    with pytest.raises(ExportError, match="exactly one"):
        write_animation(tmp_path / "f_%04d_%02d.ply", make_animation(*anim, 30))
    with pytest.raises(ExportError, match="does not match"):
        write_animation(tmp_path / "f_%04d.ply", make_animation(*anim, 30), format="obj")


def test_waveform_goes_into_the_folder(tmp_path, anim):
    import soundfile as sf

    wave = np.linspace(-0.2, 0.2, 800, dtype=np.float32)
    write_animation(tmp_path / "frames", make_animation(*anim, 30, audio=(wave, 8000)), format="obj")
    meta = json.loads((tmp_path / "frames" / "sequence.json").read_text())
    assert meta["audio"] == "audio.wav"
    back, sr = sf.read(tmp_path / "frames" / "audio.wav", dtype="float32")
    assert sr == 8000 and np.abs(back - wave).max() < 1e-4
