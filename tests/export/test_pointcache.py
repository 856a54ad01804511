"""PC2 / MDD writers and readers, checked against byte strings built from the published layout."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from scantalk.errors import ExportError
from scantalk.export import write_animation
from scantalk.export.pointcache import read_mdd, read_pc2, write_mdd, write_pc2
from tests.support.animations import make_animation, talking_sphere

# 2 frames x 3 points, values chosen to be exact in float32
FRAMES = np.array([[[0.0, 1.0, 2.0], [3.0, 4.0, 5.0], [-1.5, 0.25, 8.0]],
                   [[0.5, 1.5, 2.5], [3.5, 4.5, 5.5], [-2.0, 0.75, 9.0]]], dtype=np.float32)


def pc2_bytes(frames: np.ndarray, start: float = 0.0, rate: float = 1.0) -> bytes:
    """PC2 as documented: '<' header POINTCACHE2\\0, version, numPoints, startFrame, sampleRate,
    numSamples, then float32 xyz per point per sample."""
    t, v, _ = frames.shape
    out = b"POINTCACHE2\0" + struct.pack("<i", 1) + struct.pack("<i", v)
    out += struct.pack("<f", start) + struct.pack("<f", rate) + struct.pack("<i", t)
    for frame in frames:
        for x, y, z in frame:
            out += struct.pack("<fff", x, y, z)
    return out


def mdd_bytes(frames: np.ndarray, fps: float) -> bytes:
    """MDD as documented: '>' numFrames, numPoints, float32 time per frame, float32 xyz."""
    t, v, _ = frames.shape
    out = struct.pack(">i", t) + struct.pack(">i", v)
    for i in range(t):
        out += struct.pack(">f", i / fps)
    for frame in frames:
        for x, y, z in frame:
            out += struct.pack(">fff", x, y, z)
    return out


def test_pc2_writer_matches_the_format_byte_for_byte(tmp_path):
    write_pc2(tmp_path / "a.pc2", make_animation(FRAMES, None, 30.0))
    assert (tmp_path / "a.pc2").read_bytes() == pc2_bytes(FRAMES)
    write_pc2(tmp_path / "b.pc2", make_animation(FRAMES, None, 30.0), start_frame=1.0, sample_rate=0.5)
    assert (tmp_path / "b.pc2").read_bytes() == pc2_bytes(FRAMES, 1.0, 0.5)


def test_pc2_reader_on_hand_built_bytes(tmp_path):
    p = tmp_path / "hand.pc2"
    p.write_bytes(pc2_bytes(FRAMES, start=10.0, rate=2.0))
    cache = read_pc2(p)
    np.testing.assert_array_equal(cache.vertices, FRAMES)
    np.testing.assert_array_equal(cache.times, [10.0, 12.0])
    assert cache.start_frame == 10.0 and cache.sample_rate == 2.0


def test_mdd_writer_matches_the_format_byte_for_byte(tmp_path):
    write_mdd(tmp_path / "a.mdd", make_animation(FRAMES, None, 25.0))
    assert (tmp_path / "a.mdd").read_bytes() == mdd_bytes(FRAMES, 25.0)


def test_mdd_reader_on_hand_built_bytes(tmp_path):
    p = tmp_path / "hand.mdd"
    p.write_bytes(mdd_bytes(FRAMES, 24.0))
    cache = read_mdd(p)
    np.testing.assert_array_equal(cache.vertices, FRAMES)
    np.testing.assert_allclose(cache.times, [0.0, 1 / 24], rtol=1e-6)
    assert cache.fps == pytest.approx(24.0, rel=1e-5)


def test_endianness_differs(tmp_path):
    write_pc2(tmp_path / "a.pc2", make_animation(FRAMES, None, 30.0))
    write_mdd(tmp_path / "a.mdd", make_animation(FRAMES, None, 30.0))
    pc2 = (tmp_path / "a.pc2").read_bytes()
    mdd = (tmp_path / "a.mdd").read_bytes()
    assert pc2[12:16] == b"\x01\x00\x00\x00" and pc2[16:20] == b"\x03\x00\x00\x00"
    assert mdd[:4] == b"\x00\x00\x00\x02" and mdd[4:8] == b"\x00\x00\x00\x03"


@pytest.mark.parametrize("ext,reader", [(".pc2", read_pc2), (".mdd", read_mdd)])
def test_round_trip_through_write_animation(tmp_path, ext, reader):
    v, f = talking_sphere(9)
    write_animation(tmp_path / f"a{ext}", make_animation(v, f, 30))
    back = reader(tmp_path / f"a{ext}")
    np.testing.assert_array_equal(back.vertices, v)


@pytest.mark.parametrize("ext,reader", [(".pc2", read_pc2), (".mdd", read_mdd)])
def test_truncated_files_are_rejected(tmp_path, ext, reader):
    p = tmp_path / f"a{ext}"
    write_animation(p, make_animation(FRAMES, None, 30))
    data = p.read_bytes()
    p.write_bytes(data[:-4])
    with pytest.raises(ExportError, match="truncated"):
        reader(p)
    p.write_bytes(data[:5])
    with pytest.raises(ExportError, match="too short|truncated"):
        reader(p)
    with pytest.raises(ExportError, match="no such file"):
        reader(tmp_path / f"missing{ext}")


def test_pc2_bad_magic_and_version(tmp_path):
    p = tmp_path / "a.pc2"
    good = pc2_bytes(FRAMES)
    p.write_bytes(b"POINTCACHE3\0" + good[12:])
    with pytest.raises(ExportError, match="not a PC2"):
        read_pc2(p)
    p.write_bytes(good[:12] + struct.pack("<i", 2) + good[16:])
    with pytest.raises(ExportError, match="version"):
        read_pc2(p)
