"""Exports of the real 5,023-vertex FLAME face (needs ../shared; skipped without it)."""

from __future__ import annotations

import av
import numpy as np
import pytest
import trimesh

from scantalk.export import write_animation
from tests.export.test_gltf import decode_animation
from tests.support.animations import make_animation

pytestmark = pytest.mark.shared


@pytest.fixture(scope="module")
def flame_animation(shared_file):
    mesh = trimesh.load(shared_file("data/meshes/flame/FLAME_sample.ply"), process=False)
    v0 = np.asarray(mesh.vertices, np.float32)
    f = np.asarray(mesh.faces, np.int64)
    t = np.arange(40) / 30
    jaw = np.clip((0.02 - v0[:, 1]) / 0.08, 0, 1) * (v0[:, 2] > 0.02)  # lower front face
    opening = np.abs(np.sin(2 * np.pi * 1.7 * t)) * (t > 0.3)
    v = np.repeat(v0[None], t.size, 0)
    v[:, :, 1] -= 0.01 * opening[:, None] * jaw[None]
    v[:, :, 2] += 0.002 * (np.sin(2 * np.pi * 0.9 * t) * (t > 0.3))[:, None] * jaw[None]
    return v.astype(np.float32), f


def test_flame_glb_within_a_tenth_of_a_millimetre(tmp_path, flame_animation):
    v, f = flame_animation
    res = write_animation(tmp_path / "flame.glb", make_animation(v, f, 30), max_error=1e-4)
    back, faces, _, _ = decode_animation(tmp_path / "flame.glb")
    np.testing.assert_array_equal(faces, f)
    assert np.linalg.norm(back - v, axis=-1).max() <= 1e-4
    assert res.size_bytes < v.nbytes / 4  # much smaller than the raw cache


def test_flame_video_mouth_moves(tmp_path, flame_animation):
    v, f = flame_animation
    res = write_animation(tmp_path / "flame.mp4", make_animation(v, f, 30), size=160, side_view=True)
    with av.open(str(tmp_path / "flame.mp4")) as c:
        frames = [fr.to_ndarray(format="rgb24") for fr in c.decode(video=0)]
    assert len(frames) == 40 and frames[0].shape == (160, 320, 3)
    still = np.abs(frames[3].astype(int) - frames[0]).mean()
    moving = np.abs(frames[13].astype(int) - frames[0]).mean()  # mouth wide open
    assert moving > 5 * still + 0.1
    assert res.info["ms_per_frame_render"] < 500
