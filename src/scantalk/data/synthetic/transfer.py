"""New topologies of a mesh with an exact correspondence, for ground truth on unseen topologies.

Every new vertex is a point on the original surface, stored as (face id, barycentric coordinates)
in a :class:`Correspondence`; any per-vertex quantity of the original (a displacement sequence
(T, V, 3), a mask) transfers exactly by barycentric interpolation (:meth:`Correspondence.transfer`).
Because the rig's deformation is smooth over each triangle, the transferred sequence is the ground
truth motion of the new mesh (exactly so where new vertices coincide with original ones).

- :func:`decimate` -- surface clustering (graph-Voronoi regions around seeds spaced ``cell`` apart,
  the dual triangulation of the regions: a coarser topology); each new vertex is a seed, i.e. an
  original vertex, optionally slid to a random point of an incident triangle (``jitter``); regions
  grow along edges, so the two lips of a mouth opening never merge;
- :func:`subdivide` -- each triangle split into four at points placed randomly along its edges
  (a finer topology; new vertices lie strictly inside the original edges);
- :func:`seal_mouth` -- the mouth slit zipped shut with a strip of triangles (the same vertices,
  so the identity correspondence): the slit-free topology of raw scans and remeshed faces.

Both shuffle the vertex order (``shuffle=True``) so that nothing can rely on index alignment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scantalk.errors import MeshError
from scantalk.geometry.mesh import Mesh


@dataclass(frozen=True)
class Correspondence:
    """Where each new vertex lies on the original mesh: ``face`` (V',) int64 ids into ``faces``
    (F, 3) of the original, ``bary`` (V', 3) float64 barycentric coordinates (rows sum to 1)."""

    faces: np.ndarray
    face: np.ndarray
    bary: np.ndarray

    def transfer(self, values: np.ndarray) -> np.ndarray:
        """(..., V, C) per-vertex values of the original -> (..., V', C) on the new mesh (same dtype)."""
        vals = np.asarray(values)
        corners = self.faces[self.face]  # (V', 3)
        gathered = vals[..., corners, :]  # (..., V', 3, C)
        out = np.einsum("...vkc,vk->...vc", gathered.astype(np.float64), self.bary)
        return out.astype(vals.dtype, copy=False)

    def to_json(self) -> dict:
        return {"face": self.face.tolist(), "bary": np.round(self.bary, 12).tolist()}


def _check(mesh: Mesh) -> None:
    if mesh.is_point_cloud:
        raise MeshError(f"{mesh.name}: a new topology needs a triangle mesh, got a point cloud")


def _vertex_face(faces: np.ndarray, num_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """For each vertex one incident face and the corner (0-2) it occupies there."""
    vf = np.full(num_vertices, -1, dtype=np.int64)
    corner = np.zeros(num_vertices, dtype=np.int64)
    fid = np.repeat(np.arange(len(faces)), 3)
    cid = np.tile(np.arange(3), len(faces))
    flat = faces.reshape(-1)
    # the first face (lowest id) of each vertex: assign in reverse so earlier ids win
    vf[flat[::-1]] = fid[::-1]
    corner[flat[::-1]] = cid[::-1]
    return vf, corner


def _finish(mesh: Mesh, face: np.ndarray, bary: np.ndarray, new_faces: np.ndarray, shuffle: bool,
            rng: np.random.Generator) -> tuple[Mesh, Correspondence]:
    n = len(face)
    if shuffle:
        perm = rng.permutation(n)  # new index i holds old new-vertex perm[i]
        inv = np.empty(n, dtype=np.int64)
        inv[perm] = np.arange(n)
        face, bary, new_faces = face[perm], bary[perm], inv[new_faces]
    corr = Correspondence(mesh.faces, face.astype(np.int64), bary.astype(np.float64))
    verts = corr.transfer(mesh.vertices)
    return Mesh(verts, new_faces.astype(np.int64)), corr


def decimate(mesh: Mesh, cell: float = 0.004, *, labels: np.ndarray | None = None, jitter: float = 0.0,
             shuffle: bool = True, seed: int = 0) -> tuple[Mesh, Correspondence]:
    """Decimation by surface clustering, with an exact correspondence to ``mesh``.

    Seeds: in each cube of side ``cell``, the vertex nearest the cube's centre of mass. Every vertex
    joins its nearest seed along the mesh's edges (a graph Voronoi diagram, so each cluster is a
    connected patch and nothing is merged across an opening such as the mouth). Each original
    triangle whose corners lie in three different clusters becomes a triangle between their seeds
    (the dual of the clustering, as in ACVD-style remeshing), with the original orientation.

    Args:
        mesh: the original triangle mesh (metres).
        cell: seed spacing in mesh units; larger = coarser.
        labels: optional (V,) ints; clusters never cross between vertices of different labels.
        jitter: fraction (0-1) of the seeds moved off the original vertices, each to a random
            point of one of its incident triangles (the rest coincide with original vertices).
        shuffle: randomly permute the new vertex order.
        seed: seed of the jitter and the shuffle.

    Returns:
        (new mesh, correspondence to the original).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    _check(mesh)
    if cell <= 0:
        raise MeshError(f"{mesh.name}: decimate cell size must be > 0, got {cell}")
    rng = np.random.default_rng([seed, 3])
    v, f = mesh.vertices, mesh.faces
    n = len(v)
    lab = np.zeros(n, np.int64) if labels is None else np.asarray(labels, dtype=np.int64).reshape(-1)
    if lab.shape[0] != n:
        raise MeshError(f"{mesh.name}: labels must have one entry per vertex ({n}), got {lab.shape[0]}")
    used = np.zeros(n, bool)
    used[f.ravel()] = True
    # seeds: per (cell, label), the referenced vertex nearest the cell's centroid
    keys = np.concatenate([np.floor((v - v.min(0)) / cell).astype(np.int64), lab[:, None]], 1)
    idx = np.nonzero(used)[0]
    _, cl = np.unique(keys[idx], axis=0, return_inverse=True)
    cl = cl.reshape(-1)
    k = int(cl.max()) + 1
    cnt = np.bincount(cl, minlength=k).astype(np.float64)
    cen = np.stack([np.bincount(cl, v[idx, i], minlength=k) for i in range(3)], 1) / cnt[:, None]
    dist = np.linalg.norm(v[idx] - cen[cl], axis=1)
    order = np.lexsort((idx, dist, cl))
    first = np.ones(len(order), bool)
    first[1:] = cl[order[1:]] != cl[order[:-1]]
    seeds = np.sort(idx[order[first]])
    # graph Voronoi regions along the edges (edges between different labels are cut)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = e[lab[e[:, 0]] == lab[e[:, 1]]]
    w = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1) + 1e-12
    graph = coo_matrix((np.concatenate([w, w]), (np.concatenate([e[:, 0], e[:, 1]]),
                                                  np.concatenate([e[:, 1], e[:, 0]]))), shape=(n, n)).tocsr()
    _, _, src = dijkstra(graph, directed=False, indices=seeds, min_only=True, return_predecessors=True)
    region = np.asarray(src, dtype=np.int64)  # the seed vertex id nearest each vertex (-9999: unreached)
    nf = region[f]
    keep = (nf >= 0).all(1) & (nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])
    nf = nf[keep]
    _, uniq = np.unique(np.sort(nf, axis=1), axis=0, return_index=True)
    nf = nf[np.sort(uniq)]
    rep_v = np.unique(nf.ravel())  # the seeds that became vertices
    remap = np.full(n, -1, dtype=np.int64)
    remap[rep_v] = np.arange(len(rep_v))
    vf, corner = _vertex_face(f, n)
    face = vf[rep_v]
    bary = np.zeros((len(rep_v), 3))
    bary[np.arange(len(rep_v)), corner[rep_v]] = 1.0
    if jitter > 0:
        move = rng.random(len(rep_v)) < jitter
        wts = rng.dirichlet([4.0, 1.0, 1.0], size=len(rep_v))  # mostly near the original vertex
        # put the dominant weight on the vertex's own corner of its face
        rolled = np.take_along_axis(wts, (np.arange(3)[None, :] - corner[rep_v][:, None]) % 3, axis=1)
        bary = np.where(move[:, None], rolled, bary)
    return _finish(mesh, face, bary, remap[nf], shuffle, rng)


def subdivide(mesh: Mesh, *, spread: float = 0.3, shuffle: bool = True, seed: int = 0) -> tuple[Mesh, Correspondence]:
    """Split every triangle into four at random points along its edges (a finer, irregular topology).

    Args:
        mesh: the original triangle mesh.
        spread: each edge point is at t in [0.5 - spread, 0.5 + spread] along its edge.
        shuffle: randomly permute the new vertex order.
        seed: seed of the edge points and the shuffle.

    Returns:
        (new mesh with V + E vertices and 4F faces, correspondence to the original).
    """
    _check(mesh)
    rng = np.random.default_rng([seed, 5])
    v, f = mesh.vertices, mesh.faces
    nv = len(v)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])  # (3F, 2), edge j of face i at j*F + i
    key = np.sort(e, axis=1)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    t = rng.uniform(0.5 - spread, 0.5 + spread, len(uniq))
    mid = nv + inv.reshape(3, -1).T  # (F, 3) ids of the points on edges 01, 12, 20
    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    m01, m12, m20 = mid[:, 0], mid[:, 1], mid[:, 2]
    new_faces = np.concatenate([np.stack([a, m01, m20], 1), np.stack([m01, b, m12], 1),
                                np.stack([m20, m12, c], 1), np.stack([m01, m12, m20], 1)])
    vf, corner = _vertex_face(f, nv)
    used = vf >= 0
    if not used.all():
        raise MeshError(f"{mesh.name}: subdivide needs a mesh without unreferenced vertices")
    face = np.concatenate([vf, np.zeros(len(uniq), np.int64)])
    bary = np.zeros((nv + len(uniq), 3))
    bary[np.arange(nv), corner] = 1.0
    # each unique edge: one face containing it, and its position t from the sorted (low, high) end
    first_occ = np.full(len(uniq), -1, dtype=np.int64)
    first_occ[inv[::-1]] = np.arange(len(inv))[::-1]
    fid = first_occ % len(f)
    j = first_occ // len(f)  # which edge of that face: 0 = (0,1), 1 = (1,2), 2 = (2,0)
    lo_is_first = e[first_occ, 0] == uniq[:, 0]
    # weight of the edge's first corner (in face order) and second corner
    w_first = np.where(lo_is_first, 1.0 - t, t)
    rows = nv + np.arange(len(uniq))
    face[rows] = fid
    bary[rows, j] = w_first
    bary[rows, (j + 1) % 3] = 1.0 - w_first
    return _finish(mesh, face, bary, new_faces, shuffle, rng)


def slit_arcs(vertices: np.ndarray, loop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two arcs of a mouth opening's ordered boundary loop, split at its leftmost and rightmost
    vertices (x = the mouth's width in the model frame), both from the leftmost to the rightmost
    corner: the arc that follows the leftmost vertex in loop order first. The arcs :func:`seal_mouth`
    stitches."""
    v = np.asarray(vertices, dtype=np.float64)
    loop = np.asarray(loop, dtype=np.int64)
    i0, i1 = int(np.argmin(v[loop, 0])), int(np.argmax(v[loop, 0]))
    rolled = np.roll(loop, -i0)
    k = (i1 - i0) % len(loop)
    return rolled[: k + 1], np.concatenate([rolled[k:], rolled[:1]])[::-1]


def seal_mouth(mesh: Mesh, loop: np.ndarray | None = None) -> Mesh:
    """The same vertices with the mouth opening closed by a strip of triangles (no new vertices).

    Raw scans, remeshed faces and sculpted busts usually have no mouth slit: their lips touch and
    the surface runs across. A face whose slit is zipped shut has that topology with the original
    vertices, so the ground truth (T, V, 3) of the slit face is the ground truth of the sealed one
    (the correspondence is the identity). The upper and lower arcs of the opening (split at its
    leftmost and rightmost vertices, x = the mouth's width in the model frame) are stitched by
    rungs that advance along whichever arc is behind in relative arc length; every new triangle
    traverses its opening edge against the existing face, so the orientation stays consistent.

    Args:
        mesh: a model-frame face (metres, y up, +z front).
        loop: the opening's ordered boundary vertex ids; default
            :func:`scantalk.geometry.face.features.mouth_opening_loop`.

    Raises:
        MeshError: no mouth opening is found, or most of the strip would make edges non-manifold.
    """
    from scantalk.geometry.face.features import mouth_opening_loop

    v, f = mesh.vertices, np.asarray(mesh.faces, dtype=np.int64)
    if loop is None:
        loop = mouth_opening_loop(v, f)
    if loop is None or len(loop) < 4:
        raise MeshError("seal_mouth: no mouth opening (a boundary loop below the nose) on this mesh")
    upper, lower = slit_arcs(v, loop)

    def progress(arc: np.ndarray) -> np.ndarray:
        step = np.linalg.norm(np.diff(v[arc], axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(step)])
        return s / max(s[-1], 1e-12)

    su, sl = progress(upper), progress(lower)
    tris: list[tuple[int, int, int]] = []
    i = j = 0
    while i < len(upper) - 1 or j < len(lower) - 1:
        take_upper = j == len(lower) - 1 or (i < len(upper) - 1 and su[i + 1] <= sl[j + 1])
        if take_upper:
            tris.append((upper[i], upper[i + 1], lower[j]))
            i += 1
        else:
            tris.append((lower[j], lower[j + 1], upper[i]))
            j += 1
    # orient each new triangle against the existing half-edge of its opening edge, and skip the few
    # whose edge the mesh already uses twice (decimated corners where the lips are joined by a
    # chord): a pinhole stays there rather than a non-manifold edge
    half = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    half = half[np.isin(half, loop).all(axis=1)]  # only edges between opening vertices can clash
    existing = {(int(a), int(b)) for a, b in half}
    uses: dict[tuple[int, int], int] = {}
    for a, b in half:
        key = (min(int(a), int(b)), max(int(a), int(b)))
        uses[key] = uses.get(key, 0) + 1
    kept: list[tuple[int, int, int]] = []
    for a, b, c in (t for t in tris if len(set(t)) == 3):
        if (int(a), int(b)) in existing:
            a, b = b, a
        edges = [(min(int(x), int(y)), max(int(x), int(y))) for x, y in ((a, b), (b, c), (c, a))]
        if any(uses.get(e, 0) >= 2 for e in edges):
            continue
        for e in edges:
            uses[e] = uses.get(e, 0) + 1
        kept.append((int(a), int(b), int(c)))
    if len(kept) < max(2, len(loop) // 2):
        raise MeshError(f"seal_mouth: only {len(kept)} of {len(loop) - 2} strip triangles fit (lips already joined)")
    faces = np.concatenate([f, np.array(kept, dtype=np.int64)])
    return Mesh(v.copy(), faces)
