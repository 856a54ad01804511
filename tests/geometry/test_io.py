"""Mesh I/O: every format round-trips, vertex order is kept, polygons fan-triangulate, bad files
raise a MeshError naming the file and the problem."""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np
import pytest

from scantalk.errors import MeshError
from scantalk.geometry import Mesh, read_mesh, write_mesh
from tests.support.meshes import grid_mesh, icosphere


@pytest.fixture
def ico() -> Mesh:
    v, f = icosphere(2, 0.1)
    return Mesh(v, f)


# ----------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("name,ascii", [("m.obj", False), ("m.ply", False), ("m.ply", True), ("m.off", False)])
def test_round_trip_is_exact(tmp_path, ico, name, ascii):
    path = tmp_path / name
    write_mesh(path, ico, ascii=ascii)
    back = read_mesh(path)
    assert np.array_equal(back.vertices, ico.vertices)  # float64 written losslessly
    assert np.array_equal(back.faces, ico.faces)
    assert back.source == path


def test_float32_data_is_written_as_float_ply(tmp_path, ico):
    m32 = Mesh(ico.vertices.astype(np.float32).astype(np.float64), ico.faces)
    write_mesh(tmp_path / "a.ply", m32)
    write_mesh(tmp_path / "b.ply", ico)
    assert b"property float x" in (tmp_path / "a.ply").read_bytes()[:300]
    assert b"property double x" in (tmp_path / "b.ply").read_bytes()[:300]
    assert np.array_equal(read_mesh(tmp_path / "a.ply").vertices, m32.vertices)


@pytest.mark.parametrize("ascii", [False, True])
def test_stl_round_trip_merges_exactly_coincident_corners(tmp_path, ico, ascii):
    m32 = Mesh(ico.vertices.astype(np.float32).astype(np.float64), ico.faces)
    write_mesh(tmp_path / "m.stl", m32, ascii=ascii)
    back = read_mesh(tmp_path / "m.stl")
    # vertices come back in order of first appearance in the triangle list
    order = []
    for i in m32.faces.ravel():
        if i not in order:
            order.append(i)
    assert back.num_vertices == m32.num_vertices
    assert np.array_equal(back.vertices, m32.vertices[order])
    inv = np.empty(len(order), np.int64)
    inv[np.asarray(order)] = np.arange(len(order))
    assert np.array_equal(back.faces, inv[m32.faces])


def test_point_clouds_round_trip_as_ply_and_xyz(tmp_path):
    pts = np.random.default_rng(0).normal(size=(50, 3))
    for name in ("p.ply", "p.xyz", "p.obj"):
        write_mesh(tmp_path / name, Mesh(pts))
        back = read_mesh(tmp_path / name)
        assert back.faces is None and back.is_point_cloud
        assert np.array_equal(back.vertices, pts)


def test_stl_of_point_cloud_is_refused(tmp_path):
    with pytest.raises(MeshError, match="point cloud"):
        write_mesh(tmp_path / "p.stl", Mesh(np.zeros((5, 3)) + np.arange(5)[:, None]))


def test_write_is_atomic_and_leaves_no_temp_files(tmp_path, ico):
    path = tmp_path / "m.ply"
    path.write_bytes(b"old")
    write_mesh(path, ico)
    assert read_mesh(path).num_vertices == ico.num_vertices
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ply"]


def test_write_errors(tmp_path, ico):
    with pytest.raises(MeshError, match="unknown mesh file extension"):
        write_mesh(tmp_path / "m.fbx", ico)
    with pytest.raises(MeshError, match="does not exist"):
        write_mesh(tmp_path / "nope" / "m.ply", ico)


def test_trimesh_reads_what_we_write(tmp_path, ico):
    trimesh = pytest.importorskip("trimesh")
    for name in ("m.ply", "m.obj", "m.off", "m.stl"):
        write_mesh(tmp_path / name, ico)
        t = trimesh.load(tmp_path / name, process=False, maintain_order=True)
        assert len(t.faces) == ico.num_faces
        if not name.endswith(".stl"):
            assert np.allclose(t.vertices, ico.vertices, atol=1e-7)
            assert np.array_equal(t.faces, ico.faces)


def test_we_read_what_trimesh_writes(tmp_path, ico):
    trimesh = pytest.importorskip("trimesh")
    t = trimesh.Trimesh(ico.vertices, ico.faces, process=False)
    for ext, kw in ((".ply", {"encoding": "binary"}), (".ply", {"encoding": "ascii"}), (".obj", {}), (".off", {})):
        path = tmp_path / f"t_{kw.get('encoding', '')}{ext}"
        t.export(path, **kw)
        back = read_mesh(path)
        assert np.allclose(back.vertices, ico.vertices, atol=1e-6)
        assert np.array_equal(back.faces, ico.faces)


# ----------------------------------------------------------------------------- OBJ details


def test_obj_with_uvs_normals_polygons_and_negative_indices(tmp_path):
    text = """# a comment
mtllib x.mtl
o thing
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0 1.0
v 2 0 0 0.5 0.5 0.5
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vt 0.5 0.5
vn 0 0 1
g group1
usemtl skin
s off
f 1/1/1 2/2/1 3/3/1 4/4/1
f -4//1 5/5 -3
f 2 5 3 1 4
"""
    path = tmp_path / "poly.obj"
    path.write_text(text)
    m = read_mesh(path)
    assert m.num_vertices == 5  # never split at UVs or normals
    assert np.array_equal(m.vertices[4], [2, 0, 0])  # vertex colours ignored
    expected = [[0, 1, 2], [0, 2, 3],  # quad fan
                [1, 4, 2],  # -4 -> vertex 2 (1-based), -3 -> vertex 3
                [1, 4, 2], [1, 2, 0], [1, 0, 3]]  # pentagon fan
    assert m.faces.tolist() == expected


def test_obj_without_faces_is_a_point_cloud(tmp_path):
    path = tmp_path / "pts.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n")
    m = read_mesh(path)
    assert m.is_point_cloud and m.num_vertices == 4


# ----------------------------------------------------------------------------- PLY details


def _ply_header(fmt: str, nv: int, nf: int, vertex_props: str, face_prop: str, extra: str = "") -> bytes:
    return (f"ply\nformat {fmt} 1.0\ncomment test\nelement vertex {nv}\n{vertex_props}"
            f"element face {nf}\n{face_prop}{extra}end_header\n").encode()


@pytest.mark.parametrize("bo,fmt", [("<", "binary_little_endian"), (">", "binary_big_endian")])
def test_binary_ply_extra_props_mixed_polygons_and_trailing_element(tmp_path, bo, fmt):
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0]], np.float32)
    vprops = ("property float x\nproperty float nx\nproperty float y\nproperty float z\n"
              "property uchar red\n")
    header = _ply_header(fmt, 5, 2, vprops, "property uchar flags\nproperty list uchar uint vertex_index\n",
                         "element edge 1\nproperty int vertex1\nproperty int vertex2\n")
    body = b""
    for p in verts:
        body += struct.pack(bo + "ffffB", p[0], 9.0, p[1], p[2], 255)
    body += struct.pack(bo + "BB4I", 7, 4, 0, 1, 2, 3)
    body += struct.pack(bo + "BB3I", 7, 3, 1, 4, 2)
    body += struct.pack(bo + "ii", 0, 1)
    path = tmp_path / "m.ply"
    path.write_bytes(header + body)
    m = read_mesh(path)
    assert np.array_equal(m.vertices, verts.astype(np.float64))
    assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3], [1, 4, 2]]


def test_ascii_ply_with_quads_and_point_cloud(tmp_path):
    path = tmp_path / "a.ply"
    path.write_bytes(_ply_header("ascii", 4, 1, "property double x\nproperty double y\nproperty double z\n",
                                 "property list uchar int vertex_indices\n")
                     + b"0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n")
    assert read_mesh(path).faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    cloud = tmp_path / "c.ply"
    cloud.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                      b"property float z\nproperty float intensity\nend_header\n1 2 3 9\n4 5 6 9\n7 8 9 9\n")
    m = read_mesh(cloud)
    assert m.is_point_cloud and m.vertices.tolist() == [[1, 2, 3], [4, 5, 6], [7, 8, 9]]


def test_off_variants(tmp_path):
    path = tmp_path / "m.off"
    path.write_text("OFF # comment\n# another\n5 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n2 0 0\n"
                    "4 0 1 2 3 255 0 0\n3 1 4 2\n")
    m = read_mesh(path)
    assert m.num_vertices == 5 and m.faces.tolist() == [[0, 1, 2], [0, 2, 3], [1, 4, 2]]
    path2 = tmp_path / "c.off"
    path2.write_text("COFF 3 1 0\n0 0 0 1 1 1 1\n1 0 0 1 1 1 1\n0 1 0 1 1 1 1\n3 0 1 2\n")
    assert read_mesh(path2).faces.tolist() == [[0, 1, 2]]


def test_extension_is_case_insensitive(tmp_path, ico):
    path = tmp_path / "M.PLY"
    write_mesh(path, ico)
    assert read_mesh(path).num_faces == ico.num_faces


def test_single_triangle_is_readable(tmp_path):
    path = tmp_path / "tri.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    m = read_mesh(path)
    assert m.num_vertices == 3 and m.num_faces == 1


# ----------------------------------------------------------------------------- bad input


def _write(tmp_path: Path, name: str, data: bytes | str) -> Path:
    p = tmp_path / name
    p.write_bytes(data.encode() if isinstance(data, str) else data)
    return p


BAD_CASES = {
    "empty": ("e.ply", b"", "file is empty"),
    "unknown extension": ("m.fbx", b"whatever", "unknown mesh file extension"),
    "no extension": ("mesh", b"v 0 0 0", "unknown mesh file extension"),
    "wrong extension (binary PLY named .obj)": ("m.obj", b"ply\nformat binary_little_endian 1.0\x00\x01", "binary data"),
    "garbage bytes as PLY": ("g.ply", bytes(range(256)) * 4, "not a PLY file"),
    "garbage text as OBJ": ("g.obj", "hello world\nthis is not a mesh\n", "no vertices"),
    "NaN coordinates": ("n.obj", "v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n", "NaN or infinite"),
    "inf coordinates": ("i.off", "OFF\n3 1 0\n0 0 0\ninf 0 0\n0 1 0\n3 0 1 2\n", "NaN or infinite"),
    "huge coordinates": ("h.xyz", "0 0 0\n1e300 0 0\n0 1 0\n", "coordinates too large"),
    "face index out of range": ("r.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "out of range"),
    "face index 0 in OBJ": ("z.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "1-based"),
    "negative index too far back": ("n2.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -1 -2 -5\n", "out of range"),
    "one-vertex cloud": ("one.xyz", "1 2 3\n", "only 1 vertex"),
    "two-point PLY": ("two.ply", "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                                 "property float z\nend_header\n0 0 0\n1 1 1\n", "only 2 vertices"),
    "face with two vertices": ("f2.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", "at least 3"),
    "bad number": ("b.obj", "v 0 0 0\nv 1 x 0\nv 0 1 0\n", "bad number"),
    "PLY without end_header": ("h.ply", "ply\nformat ascii 1.0\nelement vertex 3\n", "end_header"),
    "PLY without x": ("x.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float y\nproperty float z\n"
                               "end_header\n0 0\n1 1\n2 2\n", "no 'x' property"),
    "truncated ascii PLY": ("t.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                     "property float z\nend_header\n0 0 0\n1 1 1\n", "truncated"),
    "OFF with missing faces": ("t.off", "OFF\n3 2 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", "truncated"),
    "not an OFF": ("n.off", "HELLO\n3 1 0\n", "not an OFF file"),
    "truncated binary STL": ("t.stl", b"\0" * 80 + struct.pack("<I", 10) + b"\0" * 100, "truncated or corrupt"),
    "tiny STL": ("s.stl", b"\x01\x02", "not an STL file"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_raises_mesh_error_naming_the_file(tmp_path, case):
    name, data, message = BAD_CASES[case]
    path = _write(tmp_path, name, data)
    with pytest.raises(MeshError) as err:
        read_mesh(path)
    assert str(path) in str(err.value)
    assert message in str(err.value)


def test_truncated_binary_ply_at_every_region(tmp_path, ico):
    full = tmp_path / "full.ply"
    write_mesh(full, ico)
    data = full.read_bytes()
    header_end = data.index(b"end_header\n") + len(b"end_header\n")
    for cut in (header_end + 5, header_end + 12 * 100, len(data) - 7, len(data) - 1):
        path = _write(tmp_path, f"cut{cut}.ply", data[:cut])
        with pytest.raises(MeshError, match="truncated binary PLY") as err:
            read_mesh(path)
        assert str(path) in str(err.value)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(MeshError, match="no such file"):
        read_mesh(tmp_path / "missing.obj")
    d = tmp_path / "dir.obj"
    d.mkdir()
    with pytest.raises(MeshError, match="is a directory"):
        read_mesh(d)
    with pytest.raises(MeshError, match="is a directory"):
        read_mesh(tmp_path)


def test_mesh_error_is_a_scantalk_error_and_value_error(tmp_path):
    from scantalk.errors import ScanTalkError

    with pytest.raises(ScanTalkError):
        read_mesh(tmp_path / "missing.ply")
    with pytest.raises(ValueError):
        read_mesh(tmp_path / "missing.ply")


# ----------------------------------------------------------------------------- real meshes


def test_meshtalk_template_keeps_its_6172_vertices(shared_file):
    trimesh = pytest.importorskip("trimesh")
    path = shared_file("data/meshes/other_topologies/meshtalk_face_template.obj")
    m = read_mesh(path)
    assert m.num_vertices == 6172 and m.num_faces == 12294
    t = trimesh.load(path, process=False, maintain_order=True)
    assert np.allclose(m.vertices, t.vertices) and np.array_equal(m.faces, t.faces)


@pytest.mark.parametrize("relative,nv,nf", [
    ("data/meshes/flame/FLAME_sample.ply", 5023, 9976),  # binary little endian
    ("data/meshes/vocaset_templates/FaceTalk_170725_00137_TA.ply", 5023, 9976),  # ascii
    ("data/meshes/other_topologies/spacetime_face_neutral.ply", 7118, 14037),  # ascii, 'vertex_index'
    ("data/meshes/biwi6_templates/F1.obj", 3895, 7539),
    ("data/meshes/other_topologies/mediapipe_canonical_face.obj", 468, 898),  # f v/vt
    ("data/meshes/scans/max_planck_bust_10k.obj", 10000, 19996),  # comments, usemtl
    ("data/meshes/arkit/blendshapes/Neutral.obj", 1220, 2304),  # 'o' line
])
def test_real_meshes_match_trimesh(shared_file, relative, nv, nf):
    trimesh = pytest.importorskip("trimesh")
    path = shared_file(relative)
    m = read_mesh(path)
    assert (m.num_vertices, m.num_faces) == (nv, nf)
    t = trimesh.load(path, process=False, maintain_order=True)
    assert np.allclose(m.vertices, t.vertices, rtol=0, atol=1e-6 * np.abs(t.vertices).max())
    assert np.array_equal(m.faces, t.faces)


def test_large_binary_ply_reads_whole(shared_file):
    # reading speed is measured in benchmarks/, not asserted here
    path = shared_file("data/meshes/scans/igea_statue_134k.ply")
    m = read_mesh(path)
    assert (m.num_vertices, m.num_faces) == (134345, 268686)
    assert np.isfinite(m.vertices).all() and m.faces.max() == m.num_vertices - 1


def test_large_obj_reads_whole(shared_file):
    path = shared_file("data/meshes/scans/head_scan_47k.obj")
    m = read_mesh(path)
    assert (m.num_vertices, m.num_faces) == (47653, 94445)


def test_binary_ply_of_a_large_generated_mesh_round_trips(tmp_path):
    v, f = grid_mesh(300)  # 90k vertices, 178k faces
    path = tmp_path / "g.ply"
    write_mesh(path, Mesh(v, f))
    back = read_mesh(path)
    assert np.array_equal(back.faces, f) and np.allclose(back.vertices, v)
    assert os.path.getsize(path) > 0
