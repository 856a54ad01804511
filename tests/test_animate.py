"""The end-to-end animate pipeline and `scantalk animate` on project-generated faces and audio."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

import scantalk
from scantalk.cli import join_axis_values, main
from scantalk.errors import AudioError, ExportError, MeshError
from scantalk.export import read_npz
from scantalk.geometry.io import write_mesh
from scantalk.geometry.mesh import Mesh
from scantalk.nn.inference import blend_weights, window_plan
from scantalk.pipeline import animate
from tests.support.audio import voiced_tone


def test_output_keeps_input_vertex_count_order_and_frame(face, tiny_model_dir):
    anim = animate(face, (voiced_tone(1.0), 16000), model=tiny_model_dir)
    assert anim.vertices.dtype == np.float32
    assert anim.vertices.shape == (30, face.num_vertices, 3)
    np.testing.assert_array_equal(anim.faces, face.faces)
    disp = anim.vertices - face.vertices[None].astype(np.float32)
    assert np.isfinite(anim.vertices).all()
    assert 0 < np.abs(disp).max() < 0.05  # moves, by a face-sized amount at most
    assert np.abs(np.diff(disp, axis=0)).max() > 0  # and changes over time


def test_millimetre_mesh_is_animated_in_millimetres(face, tiny_model_dir):
    wave = (voiced_tone(0.6), 16000)
    ref = animate(face, wave, model=tiny_model_dir)
    mm = Mesh(face.vertices * 1000.0, face.faces)
    out = animate(mm, wave, model=tiny_model_dir, transform=np.diag([1e-3, 1e-3, 1e-3, 1.0]))
    np.testing.assert_allclose(out.vertices / 1000.0, ref.vertices, atol=2e-6)
    guessed = animate(mm, wave, model=tiny_model_dir)
    assert guessed.report["alignment"]["units"] == "mm"
    assert np.abs(guessed.vertices - mm.vertices[None]).max() > 1e-3  # displacements are in mm


def test_repaired_scan_returns_results_on_the_original_vertices(face, tiny_model_dir):
    v = face.vertices
    rng = np.random.default_rng(0)
    # two unreferenced vertices and a tiny debris triangle far from the face
    debris = v[:3] + np.array([0.0, 0.3, 0.0])
    verts = np.concatenate([v, rng.normal(size=(2, 3)) * 0.01, debris])
    n = len(v)
    faces = np.concatenate([face.faces, [[n + 2, n + 3, n + 4]]])
    scan = Mesh(verts, faces)
    anim = animate(scan, (voiced_tone(0.5), 16000), model=tiny_model_dir)
    assert anim.vertices.shape[1] == scan.num_vertices
    assert anim.report["repair"]  # something was reported
    clean = animate(face, (voiced_tone(0.5), 16000), model=tiny_model_dir)
    np.testing.assert_allclose(anim.vertices[:, :n], clean.vertices, atol=1e-5)


def test_long_audio_is_windowed_and_blended_without_seams(face, tiny_model_dir):
    wave = (voiced_tone(3.0), 16000)
    one = animate(face, wave, model=tiny_model_dir, window_s=60.0)
    win = animate(face, wave, model=tiny_model_dir, window_s=1.0, overlap_s=0.3)
    assert win.report["timings"]["windows"] > 2
    assert win.vertices.shape == one.vertices.shape
    step = np.linalg.norm(np.diff(win.vertices, axis=0), axis=-1).max(axis=1)
    ref_step = np.linalg.norm(np.diff(one.vertices, axis=0), axis=-1).max(axis=1)
    assert step.max() <= 3.0 * ref_step.max() + 1e-7  # no jump at the seams


@pytest.mark.parametrize("total,window,overlap", [(10, 30, 6), (100, 30, 6), (301, 60, 9), (61, 30, 10)])
def test_window_plan_covers_every_frame_and_weights_sum_to_one(total, window, overlap):
    plan = window_plan(total, 30.0, window / 30.0, overlap / 30.0)
    assert plan[0][0] == 0 and plan[-1][1] == total
    acc = np.zeros(total)
    for i, (a, b) in enumerate(plan):
        ramp_in = plan[i - 1][1] - a if i else 0
        ramp_out = b - plan[i + 1][0] if i + 1 < len(plan) else 0
        acc[a:b] += blend_weights(b - a, ramp_in, ramp_out)
    assert acc.min() > 0.99 or len(plan) == 1
    assert np.all(acc > 0)


def test_bad_audio_gets_clear_errors(face, tiny_model_dir, tmp_path):
    with pytest.raises(AudioError, match="short"):
        animate(face, (np.zeros(100, np.float32), 16000), model=tiny_model_dir)
    corrupt = tmp_path / "corrupt.wav"
    corrupt.write_bytes(b"RIFF\x00\x00\x00\x00WAVEfmt garbage")
    with pytest.raises(AudioError, match="corrupt.wav"):
        animate(face, corrupt, model=tiny_model_dir)
    nan = voiced_tone(0.5)
    nan[100] = np.nan
    with pytest.raises(AudioError):
        animate(face, (nan, 16000), model=tiny_model_dir)


def test_silent_and_unusual_rates_work(face, tiny_model_dir, tmp_path):
    silent = animate(face, (np.zeros(16000, np.float32), 16000), model=tiny_model_dir)
    assert any(w.startswith("silent audio") for w in silent.report["warnings"])
    assert np.isfinite(silent.vertices).all()
    for sr, ch in [(8000, 1), (96000, 2)]:
        path = tmp_path / f"s{sr}.wav"
        sf.write(path, voiced_tone(0.5, sr, ch), sr)
        anim = animate(face, path, model=tiny_model_dir)
        assert anim.num_frames == 15


def test_not_a_face_and_closed_lips_are_reported(face, tiny_model_dir):
    from scantalk.data.synthetic.head import procedural_head
    from tests.support.meshes import icosphere

    v, f = icosphere(3, 0.1)
    ball = animate(Mesh(v, f), (voiced_tone(0.5), 16000), model=tiny_model_dir)
    assert not ball.report["face_check"]["looks_like_face"]
    assert any("does not look like a face" in w for w in ball.report["warnings"])
    assert face.num_vertices and animate(face, (voiced_tone(0.5), 16000), model=tiny_model_dir).report["mouth_opening"]
    closed = procedural_head(seed=3, resolution=600, mouth_opening=False)
    anim = animate(closed, (voiced_tone(0.5), 16000), model=tiny_model_dir)
    assert not anim.report["mouth_opening"]
    # even this coarse head's lip contact line is found: the report says the mouth is cut open for the model
    assert anim.report["mouth_cut"] and any("cut open along the lip contact line" in w for w in anim.report["warnings"])
    plain = animate(closed, (voiced_tone(0.5), 16000), model=tiny_model_dir, mouth_cut=False)
    assert any("cannot part" in w for w in plain.report["warnings"])


def test_point_cloud_and_huge_mesh_are_refused(face, tiny_model_dir):
    with pytest.raises(MeshError, match="point cloud"):
        animate(Mesh(face.vertices, None), (voiced_tone(0.5), 16000), model=tiny_model_dir)
    with pytest.raises(MeshError, match=r"max-vertices .* about \d+ s"):
        animate(face, (voiced_tone(0.5), 16000), model=tiny_model_dir, max_vertices=100)


def test_cli_animate_writes_npz_and_refuses_to_overwrite(face, tiny_model_dir, tmp_path, capsys):
    mesh_path = tmp_path / "face.ply"
    write_mesh(mesh_path, face)
    wav = tmp_path / "speech.wav"
    sf.write(wav, voiced_tone(0.8, 22050), 22050)
    out = tmp_path / "anim.npz"
    args = ["animate", str(mesh_path), str(wav), "-o", str(out), "--model", str(tiny_model_dir), "--quiet"]
    assert main(args) == 0
    with np.load(out, allow_pickle=False) as z:
        assert z["vertices"].shape == (24, face.num_vertices, 3)
        assert z["vertices"].dtype == np.float32
        np.testing.assert_array_equal(z["faces"], face.faces)
        assert float(z["fps"]) == 30.0
    capsys.readouterr()
    assert main(args) == 1
    assert "--overwrite" in capsys.readouterr().err
    assert main(args + ["--overwrite", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["file"].endswith("anim.npz") and summary["output"]["frames"] == 24 and "alignment" in summary


def test_cli_animate_exports_by_extension(face, tiny_model_dir, tmp_path):
    from scantalk.export import read_pc2

    mesh_path = tmp_path / "face.obj"
    write_mesh(mesh_path, face)
    wav = tmp_path / "speech.wav"
    sf.write(wav, voiced_tone(0.5), 16000)
    out = tmp_path / "anim.pc2"
    assert main(["animate", str(mesh_path), str(wav), "-o", str(out), "--model", str(tiny_model_dir), "-q"]) == 0
    pc2 = read_pc2(out)
    assert pc2.vertices.shape == (15, face.num_vertices, 3)
    with np.load(_npz(face, tiny_model_dir, tmp_path)) as z:
        np.testing.assert_allclose(pc2.vertices, z["vertices"], atol=1e-7)


def _npz(face, model_dir, tmp_path) -> Path:
    out = tmp_path / "same.npz"
    assert main(["animate", str(tmp_path / "face.obj"), str(tmp_path / "speech.wav"), "-o", str(out),
                 "--model", str(model_dir), "-q"]) == 0
    return out


def test_cli_missing_output_folder_is_a_clear_error(face, tiny_model_dir, tmp_path, capsys):
    mesh_path = tmp_path / "face.ply"
    write_mesh(mesh_path, face)
    wav = tmp_path / "speech.wav"
    sf.write(wav, voiced_tone(0.5), 16000)
    rc = main(["animate", str(mesh_path), str(wav), "-o", str(tmp_path / "nope" / "a.npz"),
               "--model", str(tiny_model_dir), "-q"])
    assert rc == 1
    assert "does not exist" in capsys.readouterr().err


def test_export_errors_are_export_errors(face, tiny_model_dir, tmp_path):
    anim = animate(face, (voiced_tone(0.5), 16000), model=tiny_model_dir)
    with pytest.raises(ExportError):
        anim.save(tmp_path / "anim.unknown-ext")


def test_package_animate_is_callable_again_after_touching_animation(face, tiny_model_dir):
    wave = (voiced_tone(0.5), 16000)
    first = scantalk.animate(face, wave, model=tiny_model_dir)
    assert isinstance(first, scantalk.Animation)
    second = scantalk.animate(face, wave, model=tiny_model_dir)  # once failed: the module shadowed the function
    np.testing.assert_allclose(first.vertices, second.vertices, atol=1e-6)


def test_signed_axis_values_parse_in_the_documented_spelling():
    assert join_axis_values(["animate", "m.obj", "--up", "+z", "--forward", "-y", "-o", "x.npz"]) == [
        "animate", "m.obj", "--up=+z", "--forward=-y", "-o", "x.npz"]
    assert join_axis_values(["--forward", "-o"]) == ["--forward", "-o"]  # not an axis: left alone


def test_cli_accepts_forward_minus_axis_and_stores_an_absolute_audio_path(face, tiny_model_dir, tmp_path, monkeypatch):
    # the face rotated so that it looks along -y with z up
    rot = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    mesh_path = tmp_path / "face_zup.ply"
    write_mesh(mesh_path, Mesh(face.vertices @ rot.T, face.faces))
    sf.write(tmp_path / "speech.wav", voiced_tone(0.5), 16000)
    monkeypatch.chdir(tmp_path)
    rc = main(["animate", "face_zup.ply", "speech.wav", "-o", "out.npz", "--model", str(tiny_model_dir),
               "--up", "+z", "--forward", "-y", "-q"])
    assert rc == 0
    saved = read_npz(tmp_path / "out.npz")
    assert Path(saved.audio_path).is_absolute() and Path(saved.audio_path) == tmp_path / "speech.wav"


def test_a_mesh_in_any_pose_animates_like_the_upright_one(tiny_model_dir):
    """The pose fit puts an arbitrarily rotated, scaled and moved head into the same model frame,
    so the animation in the user's frame is the upright one carried along (within 5 % of the motion)."""
    from scipy.spatial.transform import Rotation

    from scantalk.data.synthetic.head import procedural_head

    head = procedural_head(seed=0, resolution=1500, triangulation="random")  # another mesh of the reference
    wave = (voiced_tone(0.6), 16000)
    upright = animate(head, wave, model=tiny_model_dir)
    assert upright.report["alignment"]["confident"]
    r = Rotation.random(random_state=7).as_matrix()
    k, t = 250.0, np.array([12.0, -40.0, 7.0])  # quarter-millimetre units, moved
    user = Mesh(k * head.vertices @ r.T + t, head.faces)
    turned = animate(user, wave, model=tiny_model_dir)
    # the pose fit was used; the size is the reference face's (quarter-millimetres are no unit), so
    # the result is reported as unsure about the scale
    assert not turned.report["alignment"]["method"].startswith("axes")
    assert any("--units" in w for w in turned.report["alignment"]["warnings"])
    motion = upright.vertices - head.vertices[None].astype(np.float32)
    back = ((turned.vertices - user.vertices[None].astype(np.float32)) @ r.astype(np.float32)) / k
    scale = float(np.abs(motion).max())
    assert scale > 0
    assert float(np.abs(back - motion).max()) < 0.05 * scale
