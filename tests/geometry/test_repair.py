"""Scan repair: restores a damaged mesh to the clean one with a correct index map, is the identity on
clean meshes (FLAME, VOCAset, BIWI_6, Multiface templates) and cleans the raw 47k scan."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from scantalk.errors import MeshError
from scantalk.geometry import Mesh, read_mesh, repair_mesh
from scantalk.geometry import topology as T
from tests.support.meshes import face_with_mouth, grid_mesh, icosphere, two_spheres
from tests.support.shared import SHARED


def _canon(faces: np.ndarray) -> np.ndarray:
    """Rotate each face so that its smallest index comes first (keeps orientation)."""
    k = np.argmin(faces, axis=1)
    idx = (k[:, None] + np.arange(3)) % 3
    return np.take_along_axis(faces, idx, axis=1)


def _outward_flux(v: np.ndarray, f: np.ndarray) -> float:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    cen = (a + b + c) / 3
    return float(np.sum(np.einsum("ij,ij->i", cen - cen.mean(0), n)))


def _assert_identity(mesh: Mesh) -> None:
    res = repair_mesh(mesh)
    assert not res.changed, res.report
    assert res.mesh.num_vertices == mesh.num_vertices
    assert np.array_equal(res.mesh.vertices, mesh.vertices)
    assert np.array_equal(res.mesh.faces, mesh.faces)
    assert np.array_equal(res.vertex_map, np.arange(mesh.num_vertices))
    assert np.array_equal(res.input_to_repaired, np.arange(mesh.num_vertices))
    assert not res.removed.any()
    assert np.array_equal(res.face_map, np.arange(mesh.num_faces))


# ----------------------------------------------------------------------------- damaged mesh


def _damaged(seed: int = 0):
    """A clean two-component mesh and a damaged copy whose expected repair is known."""
    rng = np.random.default_rng(seed)
    cv, cf = two_spheres()
    nv0 = len(cv)
    v = [cv]
    faces = cf.copy()
    # 1. flip a quarter of the faces
    flip = rng.random(len(faces)) < 0.25
    faces[flip] = faces[flip][:, ::-1]
    # 2. duplicate vertices (within the merge tolerance) used by some faces: a seam
    src = rng.choice(642, size=20, replace=False)
    copies = nv0 + np.arange(20)
    v.append(cv[src] + 1e-12)
    for s, c in zip(src, copies):
        hit = np.flatnonzero((faces == s).any(axis=1))[:2]
        faces[hit] = np.where(faces[hit] == s, c, faces[hit])
    n = nv0 + 20
    # 3. unreferenced vertices
    unref = n + np.arange(5)
    v.append(rng.normal(scale=0.05, size=(5, 3)))
    n += 5
    # 4. debris: a small triangle floating outside the head
    debris = n + np.arange(3)
    v.append(np.array([[0.2, 0.0, 0.0], [0.201, 0.0, 0.0], [0.2, 0.001, 0.0]]))
    n += 3
    extra = [[debris[0], debris[1], debris[2]]]
    # 5. a fin on an edge of the big sphere: a non-manifold edge with a vertex of its own
    a, b = cf[10, 0], cf[10, 1]
    apex = n
    v.append(((cv[a] + cv[b]) / 2 * 1.3)[None])
    n += 1
    extra.append([a, b, apex])
    # 6. zero-area face on three collinear new vertices, and a degenerate one
    collinear = n + np.arange(3)
    v.append(np.array([[0.0, 0.0, 0.3], [0.0, 0.0, 0.31], [0.0, 0.0, 0.32]]))
    n += 3
    extra.append(list(collinear))
    extra.append([cf[5, 0], cf[5, 0], cf[5, 1]])
    # 7. duplicate faces (one reversed)
    extra.append(list(cf[20]))
    extra.append(list(cf[21][::-1]))
    damaged = Mesh(np.concatenate(v), np.concatenate([faces, np.asarray(extra, np.int64)]))
    expect = {"src": src, "copies": copies, "removed": np.concatenate([unref, debris, [apex], collinear]),
              "nv0": nv0}
    return Mesh(cv, cf), damaged, expect


def test_repair_restores_the_clean_mesh_and_maps_back():
    clean, damaged, ex = _damaged()
    res = repair_mesh(damaged)
    assert res.changed
    nv0 = ex["nv0"]
    assert np.array_equal(res.vertex_map, np.arange(nv0))
    assert np.array_equal(res.mesh.vertices, clean.vertices)
    assert np.array_equal(_canon(res.mesh.faces), _canon(clean.faces))  # same faces, order and orientation
    assert np.array_equal(res.face_map, np.arange(clean.num_faces))
    # index map: originals -> themselves, copies -> their source, removed -> nearest kept vertex
    i2r = res.input_to_repaired
    assert np.array_equal(i2r[:nv0], np.arange(nv0))
    assert np.array_equal(i2r[ex["copies"]], ex["src"])
    removed = ex["removed"]
    _, nearest = cKDTree(clean.vertices).query(damaged.vertices[removed])
    assert np.array_equal(i2r[removed], nearest)
    expected_removed = np.zeros(damaged.num_vertices, bool)
    expected_removed[removed] = True
    assert np.array_equal(res.removed, expected_removed)
    r = res.report
    assert r["merged_vertices"] == 20
    assert r["removed_degenerate_faces"] == 1 and r["removed_zero_area_faces"] == 1
    assert r["removed_duplicate_faces"] == 2
    assert r["non_manifold_edges_fixed"] == 1 and r["removed_non_manifold_faces"] == 1
    assert r["removed_debris_components"] == 1
    assert r["flipped_faces"] > 0 and r["remaining_non_manifold_edges"] == 0
    json.dumps(r)  # JSON-serialisable


def test_lift_returns_values_on_the_original_vertices():
    clean, damaged, ex = _damaged(1)
    res = repair_mesh(damaged)
    anim = np.random.default_rng(0).normal(size=(4, res.mesh.num_vertices, 3))
    lifted = res.lift(anim)
    assert lifted.shape == (4, damaged.num_vertices, 3)
    assert np.array_equal(lifted[:, ex["copies"]], anim[:, ex["src"]])
    assert np.array_equal(lifted[:, : ex["nv0"]], anim[:, res.input_to_repaired[: ex["nv0"]]])
    scalar = np.arange(res.mesh.num_vertices, dtype=float)
    assert np.array_equal(res.lift(scalar), scalar[res.input_to_repaired])
    with pytest.raises(MeshError, match="lift needs"):
        res.lift(np.zeros((3, 5, 3)))


def test_repair_is_idempotent():
    _, damaged, _ = _damaged(2)
    once = repair_mesh(damaged)
    twice = repair_mesh(once.mesh)
    assert not twice.changed


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_random_flips_are_undone_consistently_and_outward(seed):
    v, f = icosphere(3, 0.1)
    rng = np.random.default_rng(seed)
    flip = rng.random(len(f)) < 0.5
    flip[0] = True  # even the root face
    g = np.where(flip[:, None], f[:, ::-1], f)
    res = repair_mesh(Mesh(v, g))
    assert T.inconsistent_edges(res.mesh.faces) == 0
    assert np.array_equal(_canon(res.mesh.faces), _canon(f))
    assert res.report["flipped_faces"] == int(flip.sum())


def test_inside_out_closed_mesh_is_turned_outward():
    v, f = icosphere(2, 0.1)
    res = repair_mesh(Mesh(v, f[:, ::-1]))
    assert _outward_flux(v, res.mesh.faces) > 0
    assert res.report["flipped_faces"] == len(f)


def test_open_face_mask_is_oriented_away_from_its_centroid():
    v, f = face_with_mouth()
    assert _outward_flux(v, f) > 0
    _assert_identity(Mesh(v, f))
    res = repair_mesh(Mesh(v, f[:, ::-1]))
    assert np.array_equal(_canon(res.mesh.faces), _canon(f))
    # the front of the face looks towards +z
    a, b, c = v[res.mesh.faces[:, 0]], v[res.mesh.faces[:, 1]], v[res.mesh.faces[:, 2]]
    assert np.cross(b - a, c - a)[:, 2].sum() > 0


def test_flat_open_patch_keeps_its_orientation():
    v, f = grid_mesh(8)
    _assert_identity(Mesh(v, f))
    _assert_identity(Mesh(v, f[:, ::-1]))


def test_identity_on_clean_generated_meshes():
    for v, f in (icosphere(2, 0.1), two_spheres(), face_with_mouth(), face_with_mouth(1000.0), grid_mesh(5)):
        _assert_identity(Mesh(v, f))


def test_double_sided_flap_owning_a_vertex_is_kept_by_default():
    v, f = grid_mesh(6, 0.1)
    a, b = f[7, 0], f[7, 1]  # an interior edge
    apex = len(v)
    v2 = np.concatenate([v, [[v[a, 0], v[a, 1], 0.02]]])
    flap = np.array([[a, b, apex], [apex, b, a]])
    mesh = Mesh(v2, np.concatenate([f, flap]))
    res = repair_mesh(mesh)
    assert not res.changed and res.report["kept_flaps"] == 1
    assert res.report["remaining_non_manifold_edges"] == 1
    strict = repair_mesh(mesh, keep_vertex_flaps=False)
    assert strict.mesh.num_vertices == len(v) and strict.removed[apex]
    assert T.edge_topology(strict.mesh.faces).non_manifold.sum() == 0


def test_double_sided_triangle_owning_no_vertex_is_removed():
    v, f = icosphere(2, 0.1)
    e = T.edge_topology(f)
    # a triangle over three surface vertices, glued back to back with its reverse
    t = np.array([f[0, 0], f[0, 1], f[3, 2]])
    mesh = Mesh(v, np.concatenate([f, [t, t[::-1]]]))
    res = repair_mesh(mesh)
    assert res.mesh.num_faces == len(f) and res.report["kept_flaps"] == 0
    assert np.array_equal(res.mesh.faces, f)
    del e


def test_non_manifold_vertex_split_is_optional():
    # two fans touching at one vertex (a bow-tie)
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [-1, 0, 0], [-1, -1, 0]], float)
    f = np.array([[0, 1, 2], [0, 3, 4]])
    mesh = Mesh(v, f)
    assert T.non_manifold_vertices(f, 5).tolist() == [0]
    assert not repair_mesh(mesh).changed
    res = repair_mesh(mesh, split_non_manifold_vertices=True)
    assert res.mesh.num_vertices == 6 and res.vertex_map.tolist() == [0, 1, 2, 3, 4, 0]
    assert T.non_manifold_vertices(res.mesh.faces, 6).size == 0
    assert res.input_to_repaired[0] == 0


def test_point_cloud_duplicates_are_merged():
    pts = np.random.default_rng(0).normal(size=(30, 3))
    cloud = Mesh(np.concatenate([pts, pts[:4]]))
    res = repair_mesh(cloud)
    assert res.mesh.faces is None and res.mesh.num_vertices == 30
    assert np.array_equal(res.input_to_repaired[30:], np.arange(4))
    assert not res.removed.any()


def test_bad_meshes_raise_mesh_errors():
    v, f = icosphere(1)
    bad = v.copy()
    bad[3, 1] = np.nan
    with pytest.raises(MeshError, match="NaN"):
        repair_mesh(Mesh(bad, f))
    # everything degenerate: nothing left
    with pytest.raises(MeshError, match="no faces left"):
        repair_mesh(Mesh(np.zeros((3, 3)) + [[0, 0, 0], [1, 0, 0], [2, 0, 0]], np.array([[0, 1, 2]])))


def test_single_triangle_passes_through():
    m = Mesh(np.eye(3), np.array([[0, 1, 2]]))
    _assert_identity(m)


# ----------------------------------------------------------------------------- real meshes


def _shared_glob(pattern: str) -> list[Path]:
    paths = sorted(SHARED.glob(pattern))
    if not paths:
        pytest.skip(f"needs ../shared/{pattern}")
    return paths


@pytest.mark.shared
@pytest.mark.parametrize("pattern", [
    "data/meshes/flame/FLAME_sample.ply",
    "data/meshes/vocaset_templates/*.ply",
    "data/meshes/biwi6_templates/*.obj",
    "data/meshes/multiface_templates/*.ply",
])
def test_identity_on_published_templates(pattern):
    for path in _shared_glob(pattern):
        _assert_identity(read_mesh(path))


@pytest.mark.shared
def test_biwi_flaps_are_reported_not_removed():
    path = _shared_glob("data/meshes/biwi6_templates/F1.obj")[0]
    res = repair_mesh(read_mesh(path))
    assert res.report["kept_flaps"] == 2 and res.report["remaining_non_manifold_edges"] == 2


def test_raw_scan_is_cleaned(shared_file):
    mesh = read_mesh(shared_file("data/meshes/scans/head_scan_47k.obj"))
    res = repair_mesh(mesh)
    out = res.mesh
    topo = T.edge_topology(out.faces)
    assert (~T.referenced_mask(out.faces, out.num_vertices)).sum() == 0  # 62 unreferenced removed
    assert topo.non_manifold.sum() == 0  # 11 non-manifold edges fixed
    ncomp, _ = T.face_patches(out.faces, topo)
    assert ncomp == 1  # the 5 debris bits are gone
    assert T.inconsistent_edges(out.faces, topo) == 0
    assert _outward_flux(out.vertices, out.faces) > 0
    loops = T.boundary_loops(out.faces)
    assert loops[0].size == 751  # the open back is kept
    # the map is consistent: kept vertices are where they were in the input
    assert np.array_equal(out.vertices, mesh.vertices[res.vertex_map])
    assert res.removed.sum() == 63 and res.input_to_repaired.max() < out.num_vertices
    assert np.array_equal(res.input_to_repaired[res.vertex_map], np.arange(out.num_vertices))
