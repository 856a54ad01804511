"""glTF / GLB morph-target animation, decoded independently with pygltflib + numpy."""

from __future__ import annotations

import base64
import json

import numpy as np
import pygltflib
import pytest

from scantalk.errors import ExportError
from scantalk.export import write_animation
from scantalk.export.gltf import pca_basis
from tests.support.animations import make_animation, talking_sphere

_DTYPES = {5120: "i1", 5121: "u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _blob(gltf: pygltflib.GLTF2) -> bytes:
    uri = gltf.buffers[0].uri
    if uri is None:
        return gltf.binary_blob()
    assert uri.startswith("data:application/octet-stream;base64,")
    return base64.b64decode(uri.split(",", 1)[1])


def accessor(gltf: pygltflib.GLTF2, index: int) -> np.ndarray:
    """Decode one accessor from the spec: bufferView offset + accessor offset, stride, type."""
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    dtype = np.dtype(_DTYPES[acc.componentType])
    width = _WIDTH[acc.type]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    stride = view.byteStride or dtype.itemsize * width
    raw = np.frombuffer(_blob(gltf), np.uint8, count=stride * (acc.count - 1)
                        + dtype.itemsize * width, offset=start)
    rows = np.lib.stride_tricks.as_strided(raw, (acc.count, dtype.itemsize * width), (stride, 1))
    out = np.ascontiguousarray(rows).view(dtype).reshape(acc.count, width)
    return out if width > 1 else out[:, 0]


def _target_position(target) -> int:
    # pygltflib loads morph targets as plain dicts (the spec: {"POSITION": accessor})
    return target["POSITION"] if isinstance(target, dict) else target.POSITION


def decode_animation(path):
    """(vertices (T, V, 3) at the sampler's key times, faces, times, gltf) from a glTF/GLB file."""
    gltf = pygltflib.GLTF2().load(str(path))
    prim = gltf.meshes[0].primitives[0]
    base = accessor(gltf, prim.attributes.POSITION).astype(np.float64)
    faces = accessor(gltf, prim.indices).reshape(-1, 3).astype(np.int64)
    targets = np.stack([accessor(gltf, _target_position(t)) for t in (prim.targets or [])]) \
        if prim.targets else np.zeros((0,) + base.shape)
    if not gltf.animations:
        return base[None].astype(np.float32), faces, np.zeros(1), gltf
    anim = gltf.animations[0]
    channel = anim.channels[0]
    assert channel.target.path == "weights" and channel.target.node == 0
    sampler = anim.samplers[channel.sampler]
    assert sampler.interpolation == "LINEAR"
    times = accessor(gltf, sampler.input)
    weights = accessor(gltf, sampler.output).reshape(times.size, len(targets))
    verts = base[None] + np.einsum("tk,kvc->tvc", weights.astype(np.float64), targets)
    return verts.astype(np.float32), faces, times, gltf


@pytest.mark.parametrize("ext", [".gltf", ".glb"])
def test_morph_animation_round_trip(tmp_path, ext):
    v, f = talking_sphere(30, rank=4)
    wav = tmp_path / "speech.wav"
    wav.write_bytes(b"RIFF")
    res = write_animation(tmp_path / f"anim{ext}", make_animation(v, f, 25, audio_path=wav), max_error=1e-5)
    back, faces, times, gltf = decode_animation(tmp_path / f"anim{ext}")
    np.testing.assert_array_equal(faces, f)
    np.testing.assert_allclose(times, np.arange(30) / 25, atol=1e-6)
    err = np.linalg.norm(back - v, axis=-1).max()
    assert err <= 1e-5
    assert 1 <= res.info["targets"] <= 5  # rank 4 data -> a compact basis
    prim = gltf.meshes[0].primitives[0]
    assert prim.mode == pygltflib.TRIANGLES and prim.attributes.NORMAL is not None
    pos = gltf.accessors[prim.attributes.POSITION]
    np.testing.assert_allclose(pos.min, accessor(gltf, prim.attributes.POSITION).min(0))
    for t in prim.targets:  # morph-target POSITION accessors must carry min / max
        assert gltf.accessors[_target_position(t)].min is not None
    weights = accessor(gltf, gltf.animations[0].samplers[0].output)
    assert weights.min() >= -1e-6 and weights.max() <= 1.0 + 1e-6  # Blender clamps below 0
    extras = gltf.extras["scantalk"]
    assert extras["audio"]["uri"] == "speech.wav" and "cannot embed audio" in extras["audio"]["note"]
    assert any("cannot embed audio" in n for n in res.notes)
    # the mesh's default weights show frame 0
    static = accessor(gltf, prim.attributes.POSITION) + np.einsum(
        "k,kvc->vc", np.asarray(gltf.meshes[0].weights),
        np.stack([accessor(gltf, _target_position(t)) for t in prim.targets]))
    np.testing.assert_allclose(static, v[0], atol=2e-5)


def test_glb_is_valid_binary_container(tmp_path):
    v, f = talking_sphere(8)
    write_animation(tmp_path / "a.glb", make_animation(v, f, 30))
    data = (tmp_path / "a.glb").read_bytes()
    assert data[:4] == b"glTF" and int.from_bytes(data[4:8], "little") == 2
    assert int.from_bytes(data[8:12], "little") == len(data)
    json_len = int.from_bytes(data[12:16], "little")
    doc = json.loads(data[20:20 + json_len])
    assert doc["asset"]["version"] == "2.0"


def test_error_bound_picks_more_targets_for_richer_motion(tmp_path):
    rng = np.random.default_rng(1)
    v, f = talking_sphere(40, subdivisions=2, rank=1)
    rich = v + (rng.normal(size=(40, 1, 1)) * rng.normal(size=(1,) + v.shape[1:]) * 1e-3
                ).astype(np.float32)
    rich += (rng.normal(size=(40, 1, 1)) * rng.normal(size=(1,) + v.shape[1:]) * 1e-3
             ).astype(np.float32)
    coarse = pca_basis(rich, max_error=2e-2)
    fine = pca_basis(rich, max_error=1e-6)
    assert coarse.targets.shape[0] < fine.targets.shape[0]
    assert fine.max_error <= 1e-6 and coarse.max_error <= 2e-2
    np.testing.assert_allclose(fine.reconstruct(), rich, atol=1e-6)


def test_target_cap_is_reported(tmp_path):
    rng = np.random.default_rng(2)
    v, f = talking_sphere(20)
    noisy = v + rng.normal(scale=1e-3, size=v.shape).astype(np.float32)
    res = write_animation(tmp_path / "a.glb", make_animation(noisy, f, 30), max_error=1e-6, max_targets=3)
    assert res.info["targets"] == 3 and res.info["max_error"] > 1e-6
    assert any("max_targets" in n for n in res.notes)
    back, *_ = decode_animation(tmp_path / "a.glb")
    assert np.linalg.norm(back - noisy, axis=-1).max() == pytest.approx(res.info["max_error"],
                                                                         rel=1e-3)


def test_default_bound_is_about_a_tenth_of_a_millimetre_on_a_head(tmp_path):
    v, f = talking_sphere(10, radius=0.15)  # a 0.3 m object, like a FLAME head
    res = write_animation(tmp_path / "a.gltf", make_animation(v, f, 30))
    assert 0.5e-4 < res.info["error_bound"] < 2e-4
    back, *_ = decode_animation(tmp_path / "a.gltf")
    assert np.linalg.norm(back - v, axis=-1).max() <= res.info["error_bound"]


def test_static_and_single_frame(tmp_path):
    v, f = talking_sphere(1)
    res = write_animation(tmp_path / "one.glb", make_animation(v, f, 30))
    back, faces, _, gltf = decode_animation(tmp_path / "one.glb")
    assert res.info["targets"] == 0 and not gltf.animations
    np.testing.assert_allclose(back[0], v[0], atol=1e-7)


def test_waveform_audio_is_written_next_to_the_file(tmp_path):
    import soundfile as sf

    v, f = talking_sphere(4)
    wave = (0.1 * np.sin(np.arange(1600) / 5)).astype(np.float32)
    res = write_animation(tmp_path / "a.glb", make_animation(v, f, 30, audio=(wave, 16000)))
    assert tmp_path / "a.wav" in res.files
    back, sr = sf.read(tmp_path / "a.wav", dtype="float32")
    assert sr == 16000 and np.abs(back - wave).max() < 1e-4
    gltf = pygltflib.GLTF2().load(str(tmp_path / "a.glb"))
    assert gltf.extras["scantalk"]["audio"]["uri"] == "a.wav"


def test_point_cloud_gltf(tmp_path):
    v, _ = talking_sphere(5)
    write_animation(tmp_path / "p.glb", make_animation(v, None, 30))
    gltf = pygltflib.GLTF2().load(str(tmp_path / "p.glb"))
    assert gltf.meshes[0].primitives[0].mode == pygltflib.POINTS


def test_bad_options(tmp_path):
    v, f = talking_sphere(4)
    with pytest.raises(ExportError, match="max_error"):
        write_animation(tmp_path / "a.glb", make_animation(v, f, 30), max_error=0)
    with pytest.raises(ExportError, match="max_targets"):
        write_animation(tmp_path / "a.glb", make_animation(v, f, 30), max_targets=-1)


def test_library_reader_agrees_with_the_independent_decoder(tmp_path):
    from scantalk.export import read_gltf_animation

    v, f = talking_sphere(9, rank=2)
    for ext in (".gltf", ".glb"):
        write_animation(tmp_path / f"a{ext}", make_animation(v, f, 30))
        ours, faces, times = read_gltf_animation(tmp_path / f"a{ext}")
        ref, ref_faces, ref_times, _ = decode_animation(tmp_path / f"a{ext}")
        np.testing.assert_allclose(ours, ref, atol=1e-7)
        np.testing.assert_array_equal(faces, ref_faces)
        np.testing.assert_allclose(times, ref_times)
    with pytest.raises(ExportError, match="no such file"):
        read_gltf_animation(tmp_path / "missing.glb")
