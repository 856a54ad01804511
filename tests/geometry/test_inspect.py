"""`inspect_mesh` and `scantalk inspect`: counts, defects, units, mouth opening, repair plan."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scantalk.cli import main
from scantalk.geometry import Mesh, inspect_mesh, read_mesh, write_mesh
from scantalk.geometry.inspect import format_report, guess_units  # guess_units: re-exported from geometry.face
from tests.support.meshes import face_with_mouth, icosphere, two_spheres


def test_clean_closed_mesh():
    v, f = two_spheres()
    info = inspect_mesh(Mesh(v, f))
    assert info["vertices"] == len(v) and info["faces"] == len(f)
    assert info["components"] == {"count": 2, "vertices": [642, 42], "faces": [1280, 80]}
    assert info["boundary_loops"]["count"] == 0
    assert info["mouth_opening"]["likely"] is False
    assert info["orientation"]["consistent"] is True
    for key in ("non_manifold_edges", "non_manifold_vertices", "unreferenced_vertices", "duplicate_vertices",
                "degenerate_faces", "duplicate_faces"):
        assert info[key] == 0, key
    assert info["repair"]["changed"] is False
    assert info["units"]["guess"] == "m"
    json.dumps(info)


@pytest.mark.parametrize("scale,unit", [(1.0, "m"), (100.0, "cm"), (1000.0, "mm")])
def test_mouth_opening_and_units(scale, unit):
    v, f = face_with_mouth(scale)
    info = inspect_mesh(Mesh(v, f))
    assert info["units"]["guess"] == unit
    assert info["units"]["scale_to_metres"] == {"m": 1.0, "cm": 0.01, "mm": 0.001}[unit]
    assert info["boundary_loops"]["count"] == 2
    mouth = info["mouth_opening"]
    assert mouth["likely"] is True and mouth["loop"] == 1
    assert mouth["edges"] == info["boundary_loops"]["edges"][1]


def test_no_mouth_when_the_hole_is_an_eye():
    v, f = icosphere(4, 1.0)
    v = v * np.array([0.08, 0.11, 0.10])
    c = v[f].mean(axis=1)
    eye = (np.abs(c[:, 0] - 0.03) < 0.012) & (np.abs(c[:, 1] - 0.03) < 0.006) & (c[:, 2] > 0)
    keep = (c[:, 2] > -0.02) & ~eye
    info = inspect_mesh(Mesh(v, f[keep]))
    assert info["boundary_loops"]["count"] == 2
    assert info["mouth_opening"]["likely"] is False
    assert info["mouth_opening"]["candidates"]  # the eye loop was considered and rejected


def test_units_guess():
    assert guess_units(np.array([[0, 0, 0], [0.2, 0.25, 0.2]])).unit == "m"
    assert guess_units(np.array([[0, 0, 0], [18.0, 20, 10]])).unit == "cm"
    assert guess_units(np.array([[0, 0, 0], [150.0, 190, 100]])).unit == "mm"
    assert guess_units(np.array([[0, 0, 0], [1e6, 0, 0]])).unit == "unknown"


def test_defects_are_counted():
    v, f = icosphere(2, 0.1)
    nv = len(v)
    g = f.copy()
    g[:5] = g[:5, ::-1]  # inconsistent orientation
    v2 = np.concatenate([v, v[:2], [[1.0, 1, 1]]])  # 2 duplicates (unused) + 1 unreferenced
    extra = np.array([[0, 0, 1], list(f[7]), [f[9, 0], f[9, 1], nv + 2]])  # degenerate, duplicate, fin
    info = inspect_mesh(Mesh(v2, np.concatenate([g, extra])))
    assert info["unreferenced_vertices"] == 2 + 0  # the two copies; the fin apex is referenced
    assert info["duplicate_vertices"] == 2
    assert info["degenerate_faces"] == 1
    assert info["duplicate_faces"] == 1
    assert info["non_manifold_edges"] >= 1
    assert info["orientation"]["consistent"] is False and info["orientation"]["inconsistent_edges"] > 0
    rep = info["repair"]
    assert rep["changed"] is True
    assert rep["steps"]["removed_degenerate_faces"] == 1 and rep["steps"]["removed_duplicate_faces"] == 1
    assert rep["output"]["vertices"] == nv
    text = format_report(info)
    assert "INCONSISTENT" in text and "repair would give" in text


def test_point_cloud_and_tiny_mesh_are_reported():
    info = inspect_mesh(Mesh(np.random.default_rng(0).normal(size=(20, 3)) * 0.1))
    assert info["point_cloud"] is True and info["faces"] == 0
    assert any("point cloud" in w for w in info["warnings"])
    tri = inspect_mesh(Mesh(np.eye(3) * 0.1, np.array([[0, 1, 2]])))
    assert any("very small mesh" in w for w in tri["warnings"])
    assert tri["boundary_loops"]["edges"] == [3]


# ----------------------------------------------------------------------------- CLI


def test_cli_text(tmp_path, capsys):
    v, f = face_with_mouth(1000.0)
    path = tmp_path / "face.ply"
    write_mesh(path, Mesh(v, f))
    assert main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"{len(v)} vertices, {len(f)} faces" in out
    assert "mouth opening: likely" in out
    assert "units: mm" in out
    assert "repair: nothing to change" in out


def test_cli_json(tmp_path, capsys):
    v, f = icosphere(2, 0.1)
    path = tmp_path / "s.obj"
    write_mesh(path, Mesh(v, f))
    assert main(["inspect", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["vertices"] == len(v) and info["file"] == str(path)
    assert info["components"]["count"] == 1


def test_cli_bad_file(tmp_path, capsys):
    assert main(["inspect", str(tmp_path / "missing.obj")]) == 1
    err = capsys.readouterr().err
    assert "missing.obj" in err and "no such file" in err


# ----------------------------------------------------------------------------- real meshes


def test_raw_scan_report(shared_file):
    info = inspect_mesh(read_mesh(shared_file("data/meshes/scans/head_scan_47k.obj")))
    assert info["components"]["count"] == 6
    assert info["boundary_loops"]["edges"] == [751]
    assert info["non_manifold_edges"] == 11
    assert info["unreferenced_vertices"] == 62
    assert info["mouth_opening"]["likely"] is False  # lips closed
    assert info["repair"]["changed"] is True
    assert info["repair"]["steps"]["removed_unreferenced_vertices"] == 62


@pytest.mark.parametrize("relative,mouth,unit", [
    ("data/meshes/flame/FLAME_sample.ply", True, "m"),
    ("data/meshes/biwi6_templates/F1.obj", True, "m"),
    ("data/meshes/multiface_templates/20171024.ply", True, "m"),
    ("data/meshes/other_topologies/sfm_3448_mean.obj", True, "mm"),
    ("data/meshes/other_topologies/meshtalk_face_template.obj", False, "mm"),
    ("data/meshes/other_topologies/mediapipe_canonical_face.obj", False, "cm"),
])
def test_real_meshes_mouth_and_units(shared_file, relative, mouth, unit):
    info = inspect_mesh(read_mesh(shared_file(relative)))
    assert info["mouth_opening"]["likely"] is mouth
    assert info["units"]["guess"] == unit


def test_flame_mouth_is_the_32_edge_loop(shared_file):
    info = inspect_mesh(read_mesh(shared_file("data/meshes/flame/FLAME_sample.ply")))
    assert info["mouth_opening"]["edges"] == 32
    assert info["components"]["vertices"] == [3931, 546, 546]
    assert info["repair"]["changed"] is False
