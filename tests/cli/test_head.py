"""`scantalk head`: a procedural face written for users without a mesh."""

from __future__ import annotations

import numpy as np

from scantalk.cli import main
from scantalk.geometry.inspect import find_mouth_opening
from scantalk.geometry.io import read_mesh


def test_head_writes_a_face_with_a_mouth_opening(tmp_path, capsys):
    out = tmp_path / "face.obj"
    assert main(["head", str(out), "--seed", "2", "--resolution", "1500"]) == 0
    mesh = read_mesh(out)
    assert 1000 < mesh.num_vertices < 2200
    assert find_mouth_opening(mesh.vertices, mesh.faces)["likely"]
    assert 0.1 < np.ptp(mesh.vertices[:, 1]) < 0.4  # metres, head-sized
    assert main(["head", str(out)]) == 1
    assert "--overwrite" in capsys.readouterr().err
    assert main(["head", str(out), "--closed-mouth", "--overwrite", "--resolution", "1500"]) == 0
    closed = read_mesh(out)
    assert not find_mouth_opening(closed.vertices, closed.faces)["likely"]
