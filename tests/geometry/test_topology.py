"""Vectorised topology helpers against small meshes whose answers are known by construction."""

from __future__ import annotations

import numpy as np

from scantalk.geometry import topology as T
from tests.support.meshes import grid_mesh, icosphere


def test_edges_valence_and_boundary_of_a_grid():
    v, f = grid_mesh(4)
    topo = T.edge_topology(f)
    # 3x3 squares, 2 triangles each: 3*4*2 axis edges + 9 diagonals
    assert topo.edges.shape == (33, 2)
    assert topo.boundary.sum() == 12 and topo.non_manifold.sum() == 0
    assert np.all(topo.edges[:, 0] < topo.edges[:, 1])
    assert np.array_equal(np.sort(topo.edges[topo.face_edges[0]], axis=1),
                          np.sort(np.array([[f[0, 0], f[0, 1]], [f[0, 1], f[0, 2]], [f[0, 2], f[0, 0]]]), axis=1))


def test_boundary_loop_is_walked_in_order():
    v, f = grid_mesh(4)
    (loop,) = T.boundary_loops(f)
    assert loop.size == 12
    # consecutive loop vertices are grid neighbours
    step = np.abs(np.diff(v[np.r_[loop, loop[0]]], axis=0)).sum(axis=1)
    assert np.allclose(step, 1 / 3)
    assert T.boundary_loops(icosphere(1)[1]) == []


def test_components_patches_and_unreferenced():
    v1, f1 = icosphere(1)
    f = np.concatenate([f1, f1 + 42 + 1])  # vertex 42 is unreferenced
    n, lab = T.vertex_components(f, 85)
    assert n == 2 and lab[42] == -1 and set(lab[:42]) == {0} and set(lab[43:]) == {1}
    npatch, patch = T.face_patches(f)
    assert npatch == 2 and np.array_equal(patch, np.repeat([0, 1], 80))
    assert T.referenced_mask(f, 85).sum() == 84


def test_non_manifold_vertex_of_a_bow_tie():
    f = np.array([[0, 1, 2], [0, 3, 4], [0, 2, 5]])
    assert T.non_manifold_vertices(f, 6).tolist() == [0]
    fans = T.vertex_fans(f)
    assert np.unique(fans.label).size == fans.first_corner.size


def test_orientation_flips_and_moebius_residual():
    v, f = icosphere(2)
    g = f.copy()
    g[[1, 5, 9]] = g[[1, 5, 9], ::-1]
    assert T.inconsistent_edges(g) > 0
    flip, patch, residual = T.orientation_flips(g)
    assert flip.nonzero()[0].tolist() == [1, 5, 9] and residual == 0 and patch.max() == 0
    # a Moebius strip cannot be oriented
    n = 12
    top, bot = np.arange(n), np.arange(n) + n
    faces = []
    for i in range(n):
        j = (i + 1) % n
        a, b, c, d = top[i], top[j], bot[j], bot[i]
        if j == 0:  # the half twist: top joins bottom
            b, c = bot[0], top[0]
        faces += [[a, b, c], [a, c, d]]
    _, _, residual = T.orientation_flips(np.array(faces))
    assert residual > 0


def test_face_keys_identify_vertex_sets():
    f = np.array([[0, 1, 2], [2, 1, 0], [1, 2, 0], [0, 1, 3]])
    k = T.face_keys(f)
    assert k[0] == k[1] == k[2] and k[3] != k[0]


def test_fans_split_along_an_edge_path_and_edge_lengths_for_shortest_paths():
    from scipy.sparse.csgraph import dijkstra

    v, f = grid_mesh(5)  # vertex id = row * 5 + column
    path = np.array([10, 11, 12, 13, 14])  # the middle row, edge to edge
    whole = T.vertex_fans(f).label.reshape(-1, 3)
    cut = T.vertex_fans(f, split_at=np.stack([path[:-1], path[1:]], 1)).label.reshape(-1, 3)
    for p in path[1:-1]:
        at = f == p
        assert len(np.unique(whole[at])) == 1 and len(np.unique(cut[at])) == 2
    off = np.setdiff1d(np.arange(25), path)  # vertices off the path keep one fan
    for p in off[[0, 6, 12, 19]]:
        assert len(np.unique(cut[f == p])) == 1
    g = T.edge_length_graph(v, f)
    assert g.shape == (25, 25) and (g != g.T).nnz == 0 and g.nnz == 2 * T.edge_topology(f).edges.shape[0]
    assert abs(dijkstra(g, indices=0)[4] - 1.0) < 1e-9  # along the bottom row, 4 edges of 0.25
