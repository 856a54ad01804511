"""Vectorised mesh topology: edges, boundary loops, components, manifoldness, orientation.

Every function takes ``faces`` (F, 3) int64 0-based (and, where vertices matter, the
vertex count ``V``) and works on whole arrays (``np.unique`` on sorted edges,
``scipy.sparse.csgraph``); nothing loops over vertices or faces in Python, except the
ordering of boundary loops, which walks only boundary vertices.

Definitions used throughout scantalk:

* an *edge* is an unordered vertex pair used by at least one face; its *valence* is the
  number of faces using it. Valence 1: boundary edge; 2: manifold interior edge; > 2:
  non-manifold edge.
* a *component* is a set of faces connected through shared vertices (so a debris island
  touching nothing is its own component); unreferenced vertices belong to no component.
* a *patch* is a set of faces connected through manifold (valence-2) edges.
* a *non-manifold vertex* is a referenced vertex whose incident faces form more than one
  fan (edge-connected group around it), e.g. two cones touching at their tips.
* two faces sharing a manifold edge are *consistently oriented* when they traverse the edge
  in opposite directions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, connected_components

__all__ = [
    "EdgeTopology",
    "edge_topology",
    "referenced_mask",
    "face_keys",
    "vertex_components",
    "face_patches",
    "boundary_loops",
    "boundary_edge_groups",
    "non_manifold_vertices",
    "VertexFans",
    "vertex_fans",
    "edge_length_graph",
    "inconsistent_edges",
    "orientation_flips",
    "face_areas",
]


@dataclass(frozen=True)
class EdgeTopology:
    """Unique edges of a triangle mesh and their incidence.

    Attributes:
        edges: (E, 2) int64 unique edges, each sorted (small index first).
        face_edges: (F, 3) int64 edge id of face corner-edges ``(v0,v1), (v1,v2), (v2,v0)``.
        valence: (E,) int64 number of faces using each edge.
        same_dir: (F, 3) bool, True where the face traverses its edge from the small to the
            large vertex index.
    """

    edges: np.ndarray
    face_edges: np.ndarray
    valence: np.ndarray
    same_dir: np.ndarray

    @property
    def boundary(self) -> np.ndarray:
        """(E,) bool, edges with one face."""
        return self.valence == 1

    @property
    def non_manifold(self) -> np.ndarray:
        """(E,) bool, edges with more than two faces."""
        return self.valence > 2


def edge_topology(faces: np.ndarray) -> EdgeTopology:
    """Unique edges, per-face edge ids, edge valences and traversal directions of ``faces`` (F, 3)."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    f = faces.shape[0]
    a = faces.reshape(-1)
    b = faces[:, [1, 2, 0]].reshape(-1)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    if f == 0:
        z = np.zeros((0, 3), np.int64)
        return EdgeTopology(np.zeros((0, 2), np.int64), z, np.zeros(0, np.int64), z.astype(bool))
    n = int(max(hi.max(), 0)) + 1
    key = lo * n + hi
    uniq, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    edges = np.stack([uniq // n, uniq % n], axis=1)
    return EdgeTopology(edges, inverse.reshape(f, 3), counts.astype(np.int64), (a < b).reshape(f, 3))


def face_keys(faces: np.ndarray) -> np.ndarray:
    """(F,) int64 key of each face's vertex *set* (equal keys = same three vertices, any order)."""
    f = np.sort(np.asarray(faces, dtype=np.int64).reshape(-1, 3), axis=1)
    if f.shape[0] == 0:
        return np.zeros(0, np.int64)
    n = int(f.max()) + 1
    if n < 2_000_000:  # n**3 fits in int64
        return (f[:, 0] * n + f[:, 1]) * n + f[:, 2]
    _, inv = np.unique(f, axis=0, return_inverse=True)
    return inv.reshape(-1).astype(np.int64)


def referenced_mask(faces: np.ndarray | None, num_vertices: int) -> np.ndarray:
    """(V,) bool, True for vertices used by at least one face."""
    mask = np.zeros(num_vertices, dtype=bool)
    if faces is not None and len(faces):
        mask[np.asarray(faces).reshape(-1)] = True
    return mask


def vertex_components(faces: np.ndarray, num_vertices: int) -> tuple[int, np.ndarray]:
    """Components connected through shared vertices.

    Returns:
        (n, labels): the number of components and (V,) int64 labels in ``0..n-1``, numbered by
        first appearance in vertex order; unreferenced vertices get -1.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    labels = np.full(num_vertices, -1, dtype=np.int64)
    if faces.shape[0] == 0:
        return 0, labels
    rows = faces[:, [0, 1, 2]].reshape(-1)
    cols = faces[:, [1, 2, 0]].reshape(-1)
    graph = sp.coo_matrix((np.ones(rows.size, np.int8), (rows, cols)), shape=(num_vertices, num_vertices))
    _, raw = connected_components(graph, directed=True, connection="weak")
    ref = referenced_mask(faces, num_vertices)
    raw_ref = raw[ref]
    _, first, inv = np.unique(raw_ref, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    labels[ref] = rank[inv]
    return int(order.size), labels


def face_patches(faces: np.ndarray, topo: EdgeTopology | None = None) -> tuple[int, np.ndarray]:
    """Patches: faces connected through manifold (valence-2) edges. Returns (n, (F,) labels)."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    nf = faces.shape[0]
    if nf == 0:
        return 0, np.zeros(0, np.int64)
    topo = topo or edge_topology(faces)
    pairs = _manifold_face_pairs(topo)
    graph = sp.coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(nf, nf))
    n, labels = connected_components(graph, directed=False)
    return int(n), labels.astype(np.int64)


def _manifold_face_pairs(topo: EdgeTopology) -> np.ndarray:
    """(M, 2) the two faces of each manifold (valence-2) edge (no sorting: min/max per edge)."""
    nf = topo.face_edges.shape[0]
    fe = topo.face_edges.reshape(-1)
    fid = np.repeat(np.arange(nf), 3)
    ne = topo.edges.shape[0]
    lo = np.full(ne, nf, dtype=np.int64)
    hi = np.full(ne, -1, dtype=np.int64)
    np.minimum.at(lo, fe, fid)
    np.maximum.at(hi, fe, fid)
    man = topo.valence == 2
    return np.stack([lo[man], hi[man]], axis=1)


def boundary_edge_groups(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Boundary edges grouped into loops.

    Returns:
        (edges, labels, n): (B, 2) boundary edges (sorted pairs), (B,) loop label of each edge
        in ``0..n-1``, and the number of loops ``n``. Loops through a shared (bow-tie) vertex
        form one group.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if faces.shape[0] == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.int64), 0
    topo = edge_topology(faces)
    bedges = topo.edges[topo.boundary]
    if bedges.size == 0:
        return bedges, np.zeros(0, np.int64), 0
    verts, local = np.unique(bedges.reshape(-1), return_inverse=True)
    local = local.reshape(-1, 2)
    nb = verts.size
    graph = sp.coo_matrix((np.ones(len(local), np.int8), (local[:, 0], local[:, 1])), shape=(nb, nb))
    ncomp, lab = connected_components(graph, directed=False)
    return bedges, lab[local[:, 0]].astype(np.int64), int(ncomp)


def boundary_loops(faces: np.ndarray, num_vertices: int | None = None) -> list[np.ndarray]:
    """Boundary loops, most edges first, each an array of vertex indices in walking order.

    A loop is a connected set of boundary (valence-1) edges. Where boundary vertices have
    more than two boundary edges (a bow-tie or pinch), the group is split into closed walks
    along the faces' orientation (at a pinch the first unused edge is taken), each returned as
    a loop in walking order. A simple loop has as many edges as vertices.
    This is the one definition of boundary loops in scantalk (inspect, regions, the rig).
    ``num_vertices`` is accepted for signature compatibility and not needed.
    """
    bedges, lab, n = boundary_edge_groups(faces)
    if n == 0:
        return []
    verts, local = np.unique(bedges.reshape(-1), return_inverse=True)
    local = local.reshape(-1, 2)
    nb = verts.size
    graph = sp.coo_matrix((np.ones(len(local), np.int8), (local[:, 0], local[:, 1])), shape=(nb, nb))
    graph = (graph + graph.T).tocsr()
    degree = np.diff(graph.indptr)
    vlab = np.empty(nb, dtype=np.int64)
    vlab[local[:, 0]] = lab
    vlab[local[:, 1]] = lab
    loops: list[np.ndarray] = []
    groups = np.argsort(vlab, kind="stable")
    bounds = np.searchsorted(vlab[groups], np.arange(n + 1))
    for c in range(n):
        members = groups[bounds[c]:bounds[c + 1]]
        if np.all(degree[members] == 2):
            loops.append(verts[_walk_cycle(graph, int(members[0]), members.size)])
        else:
            loops.extend(_walk_pinched(faces, set(verts[members].tolist())))
    loops.sort(key=lambda x: -x.size)
    return loops


def _walk_pinched(faces: np.ndarray, members: set[int]) -> list[np.ndarray]:
    """Closed walks through a pinched group of boundary edges, along the faces' orientation: from
    each start, at a vertex with several outgoing boundary edges the first unused one is taken,
    until the walk is back at its start; walks of under 3 vertices are dropped."""
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    topo = edge_topology(f)
    corner_b = topo.boundary[topo.face_edges]  # (F, 3): is edge k of face f a boundary edge
    a = f[corner_b]
    b = f[:, [1, 2, 0]][corner_b]
    keep = np.array([x in members for x in a.tolist()], dtype=bool)
    out: dict[int, list[int]] = {}
    for x, y in zip(a[keep].tolist(), b[keep].tolist()):
        out.setdefault(x, []).append(y)
    total = int(keep.sum())
    walks: list[np.ndarray] = []
    for start in sorted(out):
        while out.get(start):
            walk = [start]
            cur = out[start].pop(0)
            steps = 0
            while cur != start and out.get(cur) and steps < total:
                walk.append(cur)
                cur = out[cur].pop(0)
                steps += 1
            if cur == start and len(walk) >= 3:
                walks.append(np.asarray(walk, dtype=np.int64))
    return walks


def _walk_cycle(graph: sp.csr_matrix, start: int, length: int) -> np.ndarray:
    out = np.empty(length, dtype=np.int64)
    prev, cur = -1, start
    indptr, indices = graph.indptr, graph.indices
    for i in range(length):
        out[i] = cur
        nbrs = indices[indptr[cur]:indptr[cur + 1]]
        nxt = int(nbrs[0]) if nbrs[0] != prev else int(nbrs[1])
        prev, cur = cur, nxt
    return out


def non_manifold_vertices(faces: np.ndarray, num_vertices: int, topo: EdgeTopology | None = None) -> np.ndarray:
    """Indices of vertices whose incident faces form more than one edge-connected fan.

    Corners (face, vertex) are linked when their faces share an edge through that vertex;
    a vertex is non-manifold when its corners fall into several groups.
    """
    fans = vertex_fans(faces, topo)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if faces.shape[0] == 0:
        return np.zeros(0, np.int64)
    nfan = np.bincount(faces.reshape(-1)[fans.first_corner], minlength=num_vertices)
    return np.flatnonzero(nfan > 1)


@dataclass(frozen=True)
class VertexFans:
    """Corner grouping: ``label`` (F*3,) fan id of each corner (face-major order);
    ``first_corner`` (n_fans,) a representative corner of each fan (the lowest corner index)."""

    label: np.ndarray
    first_corner: np.ndarray


def vertex_fans(faces: np.ndarray, topo: EdgeTopology | None = None, *,
                split_at: np.ndarray | None = None) -> VertexFans:
    """Group the corners of every vertex into fans (faces connected through edges at the vertex).

    Every edge links, for each of its two end vertices, the corners of its faces at that
    vertex (consecutive faces of a non-manifold edge are chained, so all faces on one edge
    share a fan). ``split_at`` (K, 2) vertex pairs: edges that link nothing, as if the surface
    were cut along them (an edge path then splits the fans of its inner vertices in two).
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    nf = faces.shape[0]
    if nf == 0:
        return VertexFans(np.zeros(0, np.int64), np.zeros(0, np.int64))
    topo = topo or edge_topology(faces)
    fe = topo.face_edges.reshape(-1)  # edge k of face f: (corner k, corner k+1)
    fid = np.repeat(np.arange(nf), 3)
    k = np.tile(np.arange(3), nf)
    c0 = fid * 3 + k
    c1 = fid * 3 + (k + 1) % 3
    v0 = faces.reshape(-1)
    # for each (edge, end vertex) the corners at that vertex: sort by (edge, vertex)
    edge_id = np.concatenate([fe, fe])
    vert = np.concatenate([v0, faces[:, [1, 2, 0]].reshape(-1)])
    corner = np.concatenate([c0, c1])
    # key: (edge, which end) -- the end is 0 for the edge's smaller vertex
    end = (vert != topo.edges[edge_id, 0]).astype(np.int64)
    order = np.argsort(edge_id * 2 + end, kind="stable")
    e_s, v_s, c_s = edge_id[order], vert[order], corner[order]
    same = (e_s[1:] == e_s[:-1]) & (v_s[1:] == v_s[:-1])
    if split_at is not None and len(split_at):
        n_v = int(max(topo.edges.max(), np.max(split_at))) + 1
        pairs = np.sort(np.asarray(split_at, dtype=np.int64).reshape(-1, 2), axis=1)
        cut = np.isin(topo.edges[:, 0] * n_v + topo.edges[:, 1], pairs[:, 0] * n_v + pairs[:, 1])
        same &= ~cut[e_s[:-1]]
    rows, cols = c_s[:-1][same], c_s[1:][same]
    n = nf * 3
    graph = sp.coo_matrix((np.ones(rows.size, np.int8), (rows, cols)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    _, first = np.unique(label, return_index=True)
    return VertexFans(label.astype(np.int64), first.astype(np.int64))


def edge_length_graph(vertices: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """(V, V) symmetric sparse graph of the edges of ``faces`` weighted by their length (for
    shortest paths along the surface with ``scipy.sparse.csgraph``); V = ``len(vertices)``."""
    e = edge_topology(faces).edges
    w = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    n = len(vertices)
    return sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)).tocsr()


def inconsistent_edges(faces: np.ndarray, topo: EdgeTopology | None = None) -> int:
    """Number of manifold edges whose two faces traverse them in the same direction."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if faces.shape[0] == 0:
        return 0
    topo = topo or edge_topology(faces)
    fe = topo.face_edges.reshape(-1)
    d = topo.same_dir.reshape(-1).astype(np.int64)
    forward = np.bincount(fe, weights=d, minlength=topo.edges.shape[0])
    man = topo.valence == 2
    return int(np.sum(man & (forward != 1)))


def orientation_flips(faces: np.ndarray, topo: EdgeTopology | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Per-face flips that make every patch consistently oriented.

    A breadth-first spanning forest over manifold edges fixes each face's flip relative to
    its patch's root (the lowest face index of the patch, which keeps its orientation);
    the flip parity along the tree is accumulated by pointer doubling (vectorised).

    Returns:
        (flip, patch, residual): (F,) bool faces to reverse, (F,) int64 patch label of each
        face, and the number of manifold edges still inconsistent after flipping (non-zero
        only for non-orientable patches such as a Moebius strip).
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    nf = faces.shape[0]
    if nf == 0:
        return np.zeros(0, bool), np.zeros(0, np.int64), 0
    topo = topo or edge_topology(faces)
    pf = _manifold_face_pairs(topo)
    # direction in which each face of the pair traverses the edge
    man_ids = np.flatnonzero(topo.valence == 2)
    d = topo.same_dir
    fe = topo.face_edges
    def _dir(face: np.ndarray) -> np.ndarray:
        hit = fe[face] == man_ids[:, None]
        return d[face][hit] if hit.sum() == face.size else np.array(
            [d[fi][fe[fi] == e][0] for fi, e in zip(face, man_ids)], dtype=bool)
    pd = np.stack([_dir(pf[:, 0]), _dir(pf[:, 1])], axis=1)
    # parity 1: both faces traverse the edge the same way -> one must be flipped
    parity = (pd[:, 0] == pd[:, 1]).astype(np.int64)
    a, b = np.minimum(pf[:, 0], pf[:, 1]), np.maximum(pf[:, 0], pf[:, 1])
    key, inv = np.unique(a * nf + b, return_inverse=True)
    upar = np.zeros(key.size, dtype=np.int64)
    np.maximum.at(upar, inv, parity)
    ua, ub = key // nf, key % nf
    npatch, patch = connected_components(
        sp.coo_matrix((np.ones(key.size, np.int8), (ua, ub)), shape=(nf, nf)), directed=False)
    # One BFS over a spanning forest: a virtual root (index nf) linked to the lowest face of
    # every patch, which therefore keeps its orientation.
    _, roots = np.unique(patch, return_index=True)
    rows = np.concatenate([ua, ub, np.full(roots.size, nf)])
    cols = np.concatenate([ub, ua, roots])
    vals = np.concatenate([upar + 1, upar + 1, np.ones(roots.size, np.int64)])
    graph = sp.csr_matrix((vals, (rows, cols)), shape=(nf + 1, nf + 1))
    _, pred = breadth_first_order(graph, nf, directed=True, return_predecessors=True)
    pred = pred[:nf].astype(np.int64)
    rel = (np.asarray(graph[pred, np.arange(nf)]).reshape(-1) - 1).astype(np.int8)
    rel[pred == nf] = 0
    # pointer doubling: flip[f] = xor of the relative flips along the tree path to the root
    ptr = np.where(pred == nf, np.arange(nf), pred)
    acc = rel.copy()
    while True:
        nxt = ptr[ptr]
        if np.array_equal(nxt, ptr):
            break
        acc ^= acc[ptr]
        ptr = nxt
    flip = acc.astype(bool)
    new_faces = np.where(flip[:, None], faces[:, ::-1], faces)
    residual = inconsistent_edges(new_faces)
    return flip, patch.astype(np.int64), residual


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) triangle areas in the vertices' units squared."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
