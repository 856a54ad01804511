"""New topologies with an exact ground-truth transfer through barycentric correspondence."""

from __future__ import annotations

import numpy as np
import pytest

from scantalk.data.synthetic.head import procedural_head
from scantalk.data.synthetic.rig import FaceRig, locate_mouth
from scantalk.data.synthetic.transfer import decimate, subdivide
from scantalk.errors import MeshError
from scantalk.geometry.mesh import Mesh


@pytest.fixture(scope="module")
def setup():
    head = procedural_head(seed=2, resolution=3000, triangulation="random")
    rig = FaceRig.build(head)
    rng = np.random.default_rng(0)
    tracks = rng.uniform(0, 1, (5, 5))
    disp = rig.displacements(tracks).astype(np.float64)  # (T, V, 3)
    return head, rig, disp


def _reference(head: Mesh, corr, values: np.ndarray) -> np.ndarray:
    """Slow, obvious barycentric interpolation, one new vertex at a time."""
    out = np.zeros(values.shape[:-2] + (len(corr.face), values.shape[-1]))
    for i, (f, b) in enumerate(zip(corr.face, corr.bary)):
        a, bb, c = head.faces[f]
        out[..., i, :] = b[0] * values[..., a, :] + b[1] * values[..., bb, :] + b[2] * values[..., c, :]
    return out


def test_decimated_topology_gets_exact_barycentric_ground_truth(setup):
    head, rig, disp = setup
    labels = (rig.w_jaw > 0.5).astype(int)
    new, corr = decimate(head, cell=0.006, labels=labels, jitter=0.5, seed=4)
    assert 0.2 * head.num_vertices < new.num_vertices < 0.8 * head.num_vertices
    assert np.allclose(corr.bary.sum(1), 1.0) and corr.bary.min() >= 0
    moved = corr.transfer(disp)
    assert moved.shape == (5, new.num_vertices, 3)
    np.testing.assert_allclose(moved, _reference(head, corr, disp), rtol=0, atol=1e-15)
    # the new vertices are points of the original surface, and coinciding ones carry identical motion
    np.testing.assert_allclose(new.vertices, _reference(head, corr, head.vertices), atol=1e-15)
    one_hot = corr.bary.max(1) == 1.0
    assert 0.3 < one_hot.mean() < 0.7  # half of them were slid off the original vertices
    orig = head.faces[corr.face[one_hot], np.argmax(corr.bary[one_hot], 1)]
    assert np.array_equal(new.vertices[one_hot], head.vertices[orig])
    assert np.array_equal(moved[:, one_hot], disp[:, orig])
    # the mouth stays open (labels keep the lips apart), the vertex order is shuffled
    assert locate_mouth(new).method == "opening"
    assert not np.all(np.diff(orig) > 0)


def test_subdivided_topology_is_exact_and_finer(setup):
    head, _, disp = setup
    new, corr = subdivide(head, seed=1)
    assert new.num_vertices > 3 * head.num_vertices and new.num_faces == 4 * head.num_faces
    np.testing.assert_allclose(corr.transfer(disp), _reference(head, corr, disp), rtol=0, atol=1e-15)
    inner = corr.bary.max(1) < 1.0
    assert inner.sum() == new.num_vertices - head.num_vertices
    assert np.all(np.sum(corr.bary[inner] > 0, 1) == 2)  # on an edge
    assert locate_mouth(new).method == "opening"
    assert corr.transfer(disp.astype(np.float32)).dtype == np.float32


def test_transfer_rejects_point_clouds():
    with pytest.raises(MeshError):
        decimate(Mesh(np.zeros((5, 3))))
    with pytest.raises(MeshError):
        decimate(procedural_head(resolution=500), labels=np.zeros(3))


def test_decimated_flame_face_keeps_its_mouth_and_exact_transfer(shared_file):
    from scantalk.geometry.io import read_mesh

    mesh = read_mesh(shared_file("data/meshes/vocaset_templates/FaceTalk_170731_00024_TA.ply"))
    new, corr = decimate(mesh, cell=0.0045, jitter=0.5, seed=0)
    assert 0.3 * mesh.num_vertices < new.num_vertices < 0.7 * mesh.num_vertices
    assert locate_mouth(new).method == "opening"
    disp = np.random.default_rng(0).normal(size=(2, mesh.num_vertices, 3))
    np.testing.assert_allclose(corr.transfer(disp), _reference(mesh, corr, disp), rtol=0, atol=1e-12)
    # the decimated slit can be zipped shut (the sealed-mouth training copies)
    from scantalk.data.synthetic.transfer import seal_mouth

    sealed = seal_mouth(new)
    assert locate_mouth(sealed).method != "opening" and len(sealed.faces) > len(new.faces)


def test_head_motion_is_rigid_smooth_and_starts_still():
    from scantalk.data.synthetic.generate import head_motion

    v = np.repeat(procedural_head(resolution=500).vertices[None], 60, 0).astype(np.float32)
    out = head_motion(v, 30.0, np.radians(3.0), np.random.default_rng(0))
    assert np.abs(out[0] - v[0]).max() < 1e-6
    d = lambda x: np.linalg.norm(x[:, 0] - x[:, 100], axis=-1)  # noqa: E731
    np.testing.assert_allclose(d(out), d(v), atol=1e-6)  # distances kept: rigid
    assert np.abs(out - v).max() > 0.002


def _boundary_edge_count(faces: np.ndarray) -> int:
    from scantalk.geometry.topology import edge_topology

    return int(np.sum(edge_topology(faces).valence == 1))


@pytest.mark.parametrize("triangulation", ["grid", "random"])
def test_sealed_mouth_closes_the_slit_keeping_vertices_manifold_and_orientation(triangulation):
    from scantalk.data.synthetic.transfer import seal_mouth
    from scantalk.geometry.face.features import mouth_opening_loop
    from scantalk.geometry.topology import boundary_loops, edge_topology, inconsistent_edges

    head = procedural_head(seed=4, resolution=3000, triangulation=triangulation)
    loop = mouth_opening_loop(head.vertices, head.faces)
    assert loop is not None
    sealed = seal_mouth(head)
    # the same vertices (so the same ground truth), only faces added: a strip of len(loop) - 2
    assert np.array_equal(sealed.vertices, head.vertices)
    assert np.array_equal(sealed.faces[: len(head.faces)], head.faces)
    assert len(sealed.faces) - len(head.faces) == len(loop) - 2
    # the slit's edges are interior now; the outer border is untouched
    assert _boundary_edge_count(head.faces) - _boundary_edge_count(sealed.faces) == len(loop)
    assert len(boundary_loops(sealed.faces)) == len(boundary_loops(head.faces)) - 1
    assert mouth_opening_loop(sealed.vertices, sealed.faces) is None
    assert int(edge_topology(sealed.faces).valence.max()) == 2
    assert inconsistent_edges(sealed.faces) == inconsistent_edges(head.faces) == 0
    # the strip lies in the slit: every new triangle joins the upper and the lower lip
    new = sealed.faces[len(head.faces):]
    ys = head.vertices[new, 1]
    mid = head.vertices[loop, 1].mean()
    corners = np.isin(new, loop[[np.argmin(head.vertices[loop, 0]), np.argmax(head.vertices[loop, 0])]])
    assert np.all(corners.any(1) | ((ys > mid).any(1) & (ys <= mid).any(1)))


def test_seal_mouth_refuses_a_face_without_an_opening():
    from scantalk.data.synthetic.transfer import seal_mouth

    head = procedural_head(seed=4, resolution=2000, triangulation="grid")
    sealed = seal_mouth(head)
    with pytest.raises(MeshError, match="no mouth opening"):
        seal_mouth(sealed)
