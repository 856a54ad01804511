"""The ARKit blendshape rig and the tiny PNG renderer."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from scantalk.data.synthetic.head import procedural_head
from scantalk.data.synthetic.render import contact_sheet, render, write_png
from scantalk.errors import DataError, ExportError


def test_arkit_rig_weights_are_in_unit_range_and_move_the_mouth(shared_file):
    from scantalk.data.synthetic.arkit import ArkitRig
    from scantalk.data.synthetic.rig import locate_mouth

    rig = ArkitRig.load(shared_file("data/meshes/arkit/blendshapes"))
    assert len(rig.names) >= 50 and "jawOpen" in rig.names and "mouthClose" in rig.names
    rng = np.random.default_rng(0)
    tracks = np.concatenate([np.zeros((1, 5)), np.eye(5), rng.uniform(0, 1, (20, 5))])
    w = rig.weights(tracks)
    assert w.shape == (26, len(rig.names)) and w.min() >= 0 and w.max() <= 1
    assert np.all(w[0] == 0)
    verts = rig.animate(tracks)
    disp = np.linalg.norm(verts - rig.neutral.vertices[None], axis=-1)
    assert disp[0].max() < 1e-7
    assert 0.008 < disp[1].max() < 0.02  # jaw ~1-1.5 cm
    assert all(disp[k].max() > 0.002 for k in (3, 4, 5))  # round, spread, tuck
    mouth = locate_mouth(rig.neutral)
    iu, il = mouth.centre_pair(rig.neutral.vertices)
    assert np.linalg.norm(verts[1, iu] - verts[1, il]) > 0.008  # the jaw opens the lips
    forehead = rig.neutral.vertices[:, 1] > 0.06
    assert disp[:, forehead].max() < 1e-3


def test_arkit_rig_needs_its_files(tmp_path):
    from scantalk.data.synthetic.arkit import ArkitRig

    with pytest.raises(DataError):
        ArkitRig.load(tmp_path)


def _read_png(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, hdr = 8, b"", None
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        assert struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])[0] == zlib.crc32(kind + body) & 0xFFFFFFFF
        if kind == b"IHDR":
            hdr = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    w, h = hdr[0], hdr[1]
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 1 + 3 * w)
    assert np.all(raw[:, 0] == 0)
    return raw[:, 1:].reshape(h, w, 3)


def test_render_front_and_side_and_png_roundtrip(tmp_path):
    m = procedural_head(resolution=1500)
    front = render(m.vertices, m.faces, view="front", size=96)
    side = render(m.vertices, m.faces, view="side", size=96)
    assert front.shape == (96, 96, 3) and front.dtype == np.uint8
    lit = (front < 250).any(-1)
    assert 0.3 < lit.mean() < 0.95 and (side < 250).any(-1).mean() > 0.2
    assert not np.array_equal(front, side)
    sheet = contact_sheet([[front, side]])
    write_png(tmp_path / "x.png", sheet)
    assert np.array_equal(_read_png(tmp_path / "x.png"), sheet)
    with pytest.raises(ExportError):
        render(m.vertices, m.faces, view="top")
    with pytest.raises(ExportError):
        write_png(tmp_path / "y.png", np.zeros((4, 4), np.float32))
