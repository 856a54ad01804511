"""Format selection, input validation, overwrite and atomic-write behaviour of every writer."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from scantalk.errors import ExportError
from scantalk.export import FORMATS, detect_format, mesh_sequence, write_animation
from tests.support.animations import make_animation, talking_sphere

SINGLE_FILE = ["a.npz", "a.pc2", "a.mdd", "a.gltf", "a.glb", "a.usd", "a.usda", "a.usdc"]


@pytest.fixture(scope="module")
def anim():
    return talking_sphere(6)


@pytest.mark.parametrize(
    "name,fmt,expected",
    [("a.npz", None, "npz"), ("a.PC2", None, "pc2"), ("a.mdd", None, "mdd"),
     ("a.gltf", None, "gltf"), ("a.glb", None, "glb"), ("a.usd", None, "usd"),
     ("a.usda", None, "usd"), ("a.usdc", None, "usd"), ("a.mp4", None, "mp4"),
     ("frames/", "obj", "obj"), ("frames", "ply", "ply"), ("f_%04d.ply", None, "ply"),
     ("f_%04d.obj", None, "obj"), ("a.usda", "usda", "usd"), ("a.mp4", "video", "mp4")],
)
def test_detect_format(name, fmt, expected):
    assert detect_format(name, fmt).name == expected


def test_registry_lists_every_format():
    assert set(FORMATS) == {"npz", "obj", "ply", "pc2", "mdd", "gltf", "glb", "usd", "mp4"}


@pytest.mark.parametrize("name,fmt", [("a.fbx", None), ("a.abc", None), ("a.npz", "fbx")])
def test_unknown_format_lists_supported(name, fmt):
    with pytest.raises(ExportError) as err:
        detect_format(name, fmt)
    msg = str(err.value)
    for ext in (".npz", ".pc2", ".mdd", ".gltf", ".glb", ".usd", ".mp4", "%04d"):
        assert ext in msg


def test_single_obj_file_and_bare_folder_are_explained():
    with pytest.raises(ExportError, match="%04d"):
        detect_format("anim.obj")
    with pytest.raises(ExportError, match="format='obj' or 'ply'"):
        detect_format("out/frames/")
    with pytest.raises(ExportError, match="needs a file ending"):
        detect_format("anim.npz", "glb")


BAD_INPUTS = [
    ("nan", lambda v, f: (np.where(np.arange(v.size).reshape(v.shape) == 7, np.nan, v), f, 30),
     "NaN or inf"),
    ("inf", lambda v, f: (np.where(np.arange(v.size).reshape(v.shape) == 3, np.inf, v), f, 30),
     "NaN or inf"),
    ("no frames", lambda v, f: (v[:0], f, 30), "T == 0"),
    ("2-D", lambda v, f: (v[0], f, 30), r"\(T, V, 3\)"),
    ("faces out of range", lambda v, f: (v, f + 1, 30), "out of range"),
    ("negative face", lambda v, f: (v, f - 1, 30), "out of range"),
    ("faces shape", lambda v, f: (v, f[:, :2], 30), r"\(F, 3\)"),
    ("fps zero", lambda v, f: (v, f, 0), "fps"),
    ("fps negative", lambda v, f: (v, f, -30), "fps"),
    ("fps nan", lambda v, f: (v, f, float("nan")), "fps"),
]


@pytest.mark.parametrize("name", SINGLE_FILE + ["a.mp4", "frames/"])
@pytest.mark.parametrize("case", BAD_INPUTS, ids=[c[0] for c in BAD_INPUTS])
def test_bad_input_is_rejected_without_output(tmp_path, anim, name, case):
    _, make, match = case
    v, f, fps = make(*anim)
    out = tmp_path / name
    with pytest.raises(ExportError, match=match):
        write_animation(out, make_animation(v, f, fps), format="ply" if name.endswith("/") else None)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("name", SINGLE_FILE + ["frames/", "f_%03d.ply"])
def test_existing_output_needs_overwrite(tmp_path, anim, name):
    v, f = anim
    fmt = "obj" if name == "frames/" else None
    first = write_animation(tmp_path / name, make_animation(v, f, 30), format=fmt)
    before = {p: p.stat().st_mtime_ns for p in first.files}
    with pytest.raises(ExportError, match="--overwrite") as err:
        write_animation(tmp_path / name, make_animation(v, f, 30), format=fmt)
    assert str(first.files[0].parent if name == "frames/" else first.files[0]).rstrip("/") \
        in str(err.value)
    assert {p: p.stat().st_mtime_ns for p in first.files} == before
    again = write_animation(tmp_path / name, make_animation(v[::-1], f, 30), format=fmt, overwrite=True)
    assert again.files == first.files
    names = sorted(p.name for p in tmp_path.rglob("*"))
    assert not [n for n in names if ".tmp" in n or n.endswith(".old")]


def test_missing_folder(tmp_path, anim):
    with pytest.raises(ExportError, match="does not exist"):
        write_animation(tmp_path / "nope" / "a.npz", make_animation(*anim, 30))
    with pytest.raises(ExportError, match="does not exist"):
        write_animation(tmp_path / "nope" / "frames", make_animation(*anim, 30), format="ply")


def test_parent_is_a_file(tmp_path, anim):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ExportError, match="not a folder"):
        write_animation(tmp_path / "file" / "a.pc2", make_animation(*anim, 30))


def test_unwritable_folder_message(tmp_path, anim, monkeypatch):
    # root ignores permission bits, so simulate the check's view of a read-only folder
    monkeypatch.setattr(os, "access", lambda *a, **k: False)
    with pytest.raises(ExportError, match="not writable"):
        write_animation(tmp_path / "a.glb", make_animation(*anim, 30))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0,
                    reason="root can write into read-only folders")
def test_read_only_folder(tmp_path, anim):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(ExportError, match="not writable"):
            write_animation(ro / "a.npz", make_animation(*anim, 30))
    finally:
        ro.chmod(0o755)


def test_failure_mid_write_leaves_nothing(tmp_path, anim, monkeypatch):
    v, f = anim
    calls = {"n": 0}
    real = mesh_sequence._PlyFormatter.frame

    def flaky(self, verts):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError("disk full (simulated)")
        return real(self, verts)

    monkeypatch.setattr(mesh_sequence._PlyFormatter, "frame", flaky)
    with pytest.raises(ExportError, match="disk full"):
        write_animation(tmp_path / "frames", make_animation(v, f, 30), format="ply")
    assert list(tmp_path.iterdir()) == []
    calls["n"] = 0
    with pytest.raises(ExportError, match="disk full"):
        write_animation(tmp_path / "f_%04d.ply", make_animation(v, f, 30))
    assert list(tmp_path.iterdir()) == []


def test_failure_in_single_file_writer_keeps_old_output(tmp_path, anim, monkeypatch):
    v, f = anim
    out = tmp_path / "a.npz"
    write_animation(out, make_animation(v, f, 30))
    old = out.read_bytes()

    def boom(*a, **k):
        raise OSError("simulated crash")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(ExportError, match="simulated crash"):
        write_animation(out, make_animation(v * 2, f, 30), overwrite=True)
    assert out.read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz"]


def test_unknown_option_is_an_export_error(tmp_path, anim):
    with pytest.raises(ExportError, match="unexpected keyword"):
        write_animation(tmp_path / "a.npz", make_animation(*anim, 30), colour="red")


def test_audio_notes_for_formats_without_audio(tmp_path, anim):
    wav = tmp_path / "a.wav"
    wav.write_bytes(b"RIFF")
    res = write_animation(tmp_path / "a.pc2", make_animation(*anim, 30, audio_path=wav))
    assert any("cannot hold audio" in n for n in res.notes)
    with pytest.raises(ExportError, match="audio file"):
        write_animation(tmp_path / "b.npz", make_animation(*anim, 30, audio_path=tmp_path / "missing.wav"))


def test_result_is_path_like(tmp_path, anim):
    res = write_animation(tmp_path / "a.npz", make_animation(*anim, 30))
    assert Path(os.fspath(res)) == tmp_path / "a.npz"
    assert res.size_bytes == (tmp_path / "a.npz").stat().st_size > 0
