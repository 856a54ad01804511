"""Scan repair with an index map back to the user's original vertices.

:func:`repair_mesh` turns a raw scan into a mesh DiffusionNet can use, in this order:

1. **merge duplicate vertices** closer than ``merge_tolerance`` x the bounding-box diagonal
   (default 1e-7: a clean mesh's closest distinct vertices are >= 4e-5 diagonals apart in
   every template we know, so nothing distinct is ever merged); each group is represented by
   its lowest input index;
2. **remove degenerate faces** (a repeated vertex, after merging) and **zero-area faces**
   (area <= ``degenerate_tolerance`` x longest edge^2, i.e. collinear corners);
3. **remove duplicate faces** (same three vertices, either orientation; the first is kept);
4. **fix non-manifold edges**: where more than two faces share an edge, keep the pair that
   fits the surface best (most faces on the main surface, i.e. the largest patch; then a
   pair traversing the edge in opposite directions; then the flattest fold between them)
   and drop the others; repeated until no edge has more than two faces. Dropping a sheet
   can leave a small hole (two four-edge holes on the raw 47k scan);
5. **drop debris components**: components (connected through edges, i.e. patches) with
   fewer than ``min_component_fraction`` (default 0.5%) of the largest component's vertices,
   including bits left hanging on the surface by a single vertex. FLAME's eyeballs (546 of
   3931 vertices, 14%) and Thanos' eyes (3.5%) are kept;
6. **remove unreferenced vertices**;
7. optionally (``split_non_manifold_vertices=True``) **split non-manifold vertices** (two fans
   touching at one vertex get one copy each; the copies map back to the same input vertex).
   Off by default: a vertex shared by two fans is harmless to the cotan Laplacian, mass and
   gradient operators, and registered templates have them (each Multiface template has 2,
   where two boundary loops touch), so splitting would change a published topology;
   ``scantalk inspect`` reports them;
8. **orient faces consistently** per patch (breadth-first over manifold edges from the
   patch's first face), then **outward**: a patch is flipped when the flux of
   ``(x - c) . n`` over it is negative, ``c`` being the patch's area-weighted centroid. For a
   closed patch this is 3 x its signed volume (so normals point out); for an open patch such
   as a face mask or a scan with an open back it means normals point away from the patch's
   centroid (out of the head, towards +z for a face in the VOCA frame). A flat patch (flux
   about 0) keeps its orientation.

**Registered templates are left untouched.** Each BIWI_6 template has two "flaps": a
triangle glued back to back with its own reverse, hanging on one (non-manifold) edge, whose
third vertex belongs to nothing else. That vertex is part of the published topology (it has
ground-truth motion and the reference operators include it), so by default
(``keep_vertex_flaps=True``) such double-sided flaps that own a vertex are kept as they are
and reported (``report["kept_flaps"]``); their edges are the only non-manifold edges repair
leaves. Double-sided triangles that own no vertex (as in the raw scan) are ordinary
duplicates and are removed. With this rule repair is exactly the identity (same vertices,
same faces in the same order) on FLAME_sample and the VOCAset, BIWI_6 and Multiface
templates.

The index map: ``vertex_map[r]`` is the input index of repaired vertex ``r``;
``input_to_repaired[i]`` is the repaired vertex that represents input vertex ``i``: itself,
its merge representative, or (for vertices that were removed: unreferenced, debris,
orphaned by dropped faces) the **nearest kept vertex** in space. ``lift`` uses it to return
per-vertex results (e.g. an animation) on the original vertices: removed vertices follow
their nearest kept neighbour.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from scantalk.errors import MeshError
from scantalk.geometry import topology as T
from scantalk.geometry.mesh import Mesh

__all__ = ["RepairResult", "repair_mesh"]


@dataclass(frozen=True, eq=False)
class RepairResult:
    """What :func:`repair_mesh` returns.

    Attributes:
        mesh: the repaired :class:`Mesh` (R vertices, same units and frame as the input).
        vertex_map: (R,) int64, input index of each repaired vertex (increasing, except for
            copies made by splitting non-manifold vertices, which are appended at the end).
        input_to_repaired: (V_in,) int64, the repaired vertex representing each input vertex
            (merged duplicates -> their representative; removed vertices -> nearest kept one).
        removed: (V_in,) bool, input vertices that were dropped (not merged, not kept).
        face_map: (F_out,) int64, input face index of each repaired face.
        report: JSON-serialisable summary of every change (counts per step, parameters).
    """

    mesh: Mesh
    vertex_map: np.ndarray
    input_to_repaired: np.ndarray
    removed: np.ndarray
    face_map: np.ndarray
    report: dict[str, Any] = field(default_factory=dict)

    @property
    def changed(self) -> bool:
        """False when repair was the identity."""
        return bool(self.report.get("changed", True))

    def lift(self, values: np.ndarray) -> np.ndarray:
        """Per-vertex values on the repaired mesh -> the same values on the input vertices.

        Args:
            values: (..., R, C) (e.g. an animation (T, R, 3)) or (R,).

        Returns:
            (..., V_in, C) = ``values[..., input_to_repaired, :]`` (or (V_in,) for 1-D input).
        """
        arr = np.asarray(values)
        r = self.mesh.num_vertices
        if arr.ndim == 1:
            if arr.shape[0] != r:
                raise MeshError(f"{self.mesh.name}: lift needs {r} per-vertex values, got {arr.shape[0]}")
            return arr[self.input_to_repaired]
        if arr.ndim < 2 or arr.shape[-2] != r:
            raise MeshError(f"{self.mesh.name}: lift needs values of shape (..., {r}, C), got {arr.shape}")
        return arr[..., self.input_to_repaired, :]


def _cluster_duplicates(v: np.ndarray, tol: float) -> np.ndarray:
    """(V,) representative (lowest index) of each vertex's group of points within ``tol``."""
    n = v.shape[0]
    rep = np.arange(n)
    if n < 2:
        return rep
    if tol <= 0:
        _, inv = np.unique(v + 0.0, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        first = np.full(inv.max() + 1, n, dtype=np.int64)
        np.minimum.at(first, inv, np.arange(n))
        return first[inv]
    pairs = cKDTree(v).query_pairs(tol, output_type="ndarray")
    if len(pairs) == 0:
        return rep
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    g = sp.coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    first = np.full(lab.max() + 1, n, dtype=np.int64)
    np.minimum.at(first, lab, np.arange(n))
    return first[lab]


def _patch_vertex_counts(faces: np.ndarray, patch: np.ndarray, npatch: int) -> np.ndarray:
    """(n_patch,) number of distinct vertices of each patch."""
    key = np.unique(np.repeat(patch, 3) * (int(faces.max()) + 1) + faces.reshape(-1))
    return np.bincount(key // (int(faces.max()) + 1), minlength=npatch)


def _vertex_flaps(faces: np.ndarray, topo: T.EdgeTopology, num_vertices: int, max_faces: int = 8) -> np.ndarray:
    """(F,) bool: faces of double-sided flaps that own a vertex (see module docstring)."""
    nf = faces.shape[0]
    out = np.zeros(nf, dtype=bool)
    if nf == 0:
        return out
    _, inv, counts = np.unique(T.face_keys(faces), return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    paired = counts[inv] == 2
    if not paired.any():
        return out
    # the two faces of a pair must have opposite orientation (one is the other reversed)
    idx = np.flatnonzero(paired)
    order = np.argsort(inv[idx], kind="stable")
    pairs = idx[order].reshape(-1, 2)
    a, b = faces[pairs[:, 0]], faces[pairs[:, 1]]
    # b is a reversed when b equals a rotation of a[::-1]
    ra = a[:, ::-1]
    opposite = np.zeros(len(pairs), dtype=bool)
    for s in range(3):
        opposite |= np.all(np.roll(ra, s, axis=1) == b, axis=1)
    double = np.zeros(nf, dtype=bool)
    double[pairs[opposite].reshape(-1)] = True
    if not double.any():
        return out
    npatch, patch = T.face_patches(faces, topo)
    psize = np.bincount(patch, minlength=npatch)
    pdouble = np.bincount(patch, weights=double.astype(np.float64), minlength=npatch)
    cand = (pdouble == psize) & (psize <= max_faces) & (psize < nf)
    if not cand.any():
        return out
    # a patch owns vertex v when every face using v is in the patch
    corner_patch = np.repeat(patch, 3)
    v = faces.reshape(-1)
    lo = np.full(num_vertices, np.iinfo(np.int64).max, dtype=np.int64)
    hi = np.full(num_vertices, -1, dtype=np.int64)
    np.minimum.at(lo, v, corner_patch)
    np.maximum.at(hi, v, corner_patch)
    owned = (lo == hi) & (hi >= 0)
    owns = np.zeros(npatch, dtype=bool)
    owns[hi[owned]] = True
    keep_patch = cand & owns
    return keep_patch[patch]


def _fix_non_manifold_edges(vertices: np.ndarray, faces: np.ndarray, active: np.ndarray,
                            max_rounds: int = 20) -> tuple[np.ndarray, int]:
    """Deactivate faces until no edge has more than two active faces.

    On each non-manifold edge the pair of faces that is kept maximises, in this order: the
    number of its faces on the main surface (the largest patch), whether the two traverse the
    edge in opposite directions (consistent orientation), and how flat the fold between them
    is (the dot product of their consistently oriented normals). The other faces are dropped.

    Returns the new active mask and the number of non-manifold edges found at the start.
    """
    active = active.copy()
    fixed = 0
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    normals = np.cross(b - a, c - a)
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, norm, out=np.zeros_like(normals), where=norm > 0)
    areas = norm[:, 0]
    for _ in range(max_rounds):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        sub = faces[idx]
        topo = T.edge_topology(sub)
        nm = np.flatnonzero(topo.non_manifold)
        if nm.size == 0:
            break
        if fixed == 0:
            fixed = int(nm.size)
        npatch, patch = T.face_patches(sub, topo)
        main = patch == np.argmax(np.bincount(patch, minlength=npatch))
        fe = topo.face_edges.reshape(-1)
        fid = np.repeat(np.arange(idx.size), 3)
        dirs = topo.same_dir.reshape(-1)
        is_nm = np.isin(fe, nm)
        order = np.argsort(fe[is_nm], kind="stable")
        e_s, f_s, d_s = fe[is_nm][order], fid[is_nm][order], dirs[is_nm][order]
        bounds = np.flatnonzero(np.r_[True, e_s[1:] != e_s[:-1], True])
        drop: list[int] = []
        for s, t in zip(bounds[:-1], bounds[1:]):
            fs, ds = f_s[s:t], d_s[s:t]
            if fs.size > 8:  # a pathological fan: only the 8 most plausible faces compete
                pick = np.lexsort((-areas[idx[fs]], -main[fs].astype(int)))[:8]
                fs, ds = fs[pick], ds[pick]
            best: tuple[float, ...] | None = None
            keep = (int(fs[0]), int(fs[1]))
            for i in range(fs.size):
                for j in range(i + 1, fs.size):
                    fi, fj = int(fs[i]), int(fs[j])
                    opposite = bool(ds[i] != ds[j])
                    dot = float(normals[idx[fi]] @ normals[idx[fj]])
                    score = (float(main[fi]) + float(main[fj]), float(opposite), dot if opposite else -dot)
                    if best is None or score > best:
                        best, keep = score, (fi, fj)
            drop.extend(int(f) for f in f_s[s:t] if int(f) not in keep)
        active[idx[np.unique(np.asarray(drop, dtype=np.int64))]] = False
    return active, fixed


def _orient(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, int]:
    """(F,) bool faces to reverse for consistent, outward orientation; and residual inconsistencies."""
    flip, patch, residual = T.orientation_flips(faces)
    oriented = np.where(flip[:, None], faces[:, [0, 2, 1]], faces)
    v = vertices
    a, b, c = v[oriented[:, 0]], v[oriented[:, 1]], v[oriented[:, 2]]
    n2 = np.cross(b - a, c - a)  # 2 x area vector
    area = 0.5 * np.linalg.norm(n2, axis=1)
    cen = (a + b + c) / 3.0
    npatch = int(patch.max()) + 1 if patch.size else 0
    w = np.bincount(patch, weights=area, minlength=npatch)
    w_safe = np.where(w > 0, w, 1.0)
    pc = np.stack([np.bincount(patch, weights=area * cen[:, k], minlength=npatch) for k in range(3)], 1)
    pc = pc / w_safe[:, None]
    term = np.einsum("ij,ij->i", cen - pc[patch], n2)
    flux = np.bincount(patch, weights=term, minlength=npatch)
    # "flat" threshold: 1e-9 of (patch area x mesh size); a double-sided flap or a plane has
    # a flux of pure rounding noise and keeps its orientation
    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0))) if v.size else 0.0
    outward_flip = flux < -1e-9 * w * diag
    flip ^= outward_flip[patch]
    return flip, residual


def repair_mesh(
    mesh: Mesh,
    *,
    merge_tolerance: float = 1e-7,
    degenerate_tolerance: float = 1e-10,
    min_component_fraction: float = 0.005,
    keep_vertex_flaps: bool = True,
    split_non_manifold_vertices: bool = False,
    orient: bool = True,
) -> RepairResult:
    """Clean a scan (see the module docstring for the steps and rules) and keep the index map.

    Args:
        mesh: the input mesh (any units) or point cloud (only duplicate points are merged).
        merge_tolerance: vertices closer than this fraction of the bounding-box diagonal are
            merged (0: only bit-identical positions; negative: no merging).
        degenerate_tolerance: faces with area <= this x (longest edge)^2 are zero-area.
        min_component_fraction: components with fewer vertices than this fraction of the
            largest component are debris and dropped (0 keeps every component).
        keep_vertex_flaps: keep double-sided flaps that own a vertex (registered templates
            such as BIWI_6 have them); False removes them too.
        split_non_manifold_vertices: give each fan at a non-manifold vertex its own copy
            (off by default: such vertices do not harm the operators, and registered
            templates have them, e.g. 2 per Multiface template where boundary loops touch).
        orient: make faces consistently and outwardly oriented.

    Returns:
        a :class:`RepairResult`; ``result.mesh`` is ``mesh``'s data unchanged when nothing needed
        repair (``result.report["changed"] is False``).

    Raises:
        MeshError: NaN/inf coordinates, face indices out of range, or nothing left after repair.
    """
    v_in = np.asarray(mesh.vertices, dtype=np.float64)
    n_in = v_in.shape[0]
    name = mesh.name
    if n_in == 0:
        raise MeshError(f"{name}: cannot repair a mesh without vertices")
    if not np.isfinite(v_in).all():
        bad = int(np.flatnonzero(~np.isfinite(v_in).all(axis=1))[0])
        raise MeshError(f"{name}: vertex {bad} has NaN or infinite coordinates; fix the input before repair")
    faces_in = mesh.faces
    if faces_in is not None and faces_in.size and (faces_in.min() < 0 or faces_in.max() >= n_in):
        raise MeshError(f"{name}: face index out of range 0..{n_in - 1}")
    params = dict(merge_tolerance=merge_tolerance, degenerate_tolerance=degenerate_tolerance,
                  min_component_fraction=min_component_fraction, keep_vertex_flaps=keep_vertex_flaps,
                  split_non_manifold_vertices=split_non_manifold_vertices, orient=orient)
    report: dict[str, Any] = {"input": {"vertices": n_in, "faces": mesh.num_faces}, "parameters": params}
    with np.errstate(over="ignore", invalid="ignore"):
        diag = float(np.linalg.norm(v_in.max(axis=0) - v_in.min(axis=0)))
    if not np.isfinite(diag) or float(np.abs(v_in).max()) > 1e15:
        raise MeshError(f"{name}: coordinates too large (|x| up to {float(np.abs(v_in).max()):.3g}) to repair")

    # 1. duplicate vertices
    if merge_tolerance < 0:
        rep = np.arange(n_in)
    else:
        rep = _cluster_duplicates(v_in, merge_tolerance * diag)
    merged = rep != np.arange(n_in)
    report["merged_vertices"] = int(merged.sum())

    if mesh.is_point_cloud:
        keep_v = ~merged
        return _finish(mesh, v_in, None, np.zeros(0, np.int64), keep_v, rep, merged, report)

    faces = rep[faces_in]
    face_ids = np.arange(faces.shape[0])

    # 2. degenerate and zero-area faces
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])
    a, b, c = v_in[faces[:, 0]], v_in[faces[:, 1]], v_in[faces[:, 2]]
    areas = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    longest2 = np.max(np.stack([((b - a) ** 2).sum(1), ((c - b) ** 2).sum(1), ((a - c) ** 2).sum(1)], 1), axis=1)
    zero_area = ~repeated & (areas <= degenerate_tolerance * longest2)
    report["removed_degenerate_faces"] = int(repeated.sum())
    report["removed_zero_area_faces"] = int(zero_area.sum())
    ok = ~(repeated | zero_area)
    faces, face_ids, areas = faces[ok], face_ids[ok], areas[ok]

    # flaps owning a vertex (registered templates) are protected from the next steps
    topo = T.edge_topology(faces)
    protected = _vertex_flaps(faces, topo, n_in) if keep_vertex_flaps else np.zeros(len(faces), bool)
    report["kept_flaps"] = int(protected.sum() // 2)

    # 3. duplicate faces (among unprotected faces; keep the first)
    active = ~protected
    key = T.face_keys(faces)
    sub = np.flatnonzero(active)
    if sub.size:
        _, first = np.unique(key[sub], return_index=True)
        dup = np.ones(sub.size, dtype=bool)
        dup[first] = False
        active[sub[dup]] = False
        report["removed_duplicate_faces"] = int(dup.sum())
    else:
        report["removed_duplicate_faces"] = 0

    # 4. non-manifold edges (among unprotected faces)
    before = int(active.sum())
    active, nm_fixed = _fix_non_manifold_edges(v_in, faces, active)
    report["non_manifold_edges_fixed"] = int(nm_fixed)
    report["removed_non_manifold_faces"] = before - int(active.sum())
    keep_f = active | protected
    faces, face_ids = faces[keep_f], face_ids[keep_f]

    # 5. debris: small patches (edge-connected; after step 4 only flaps have non-manifold edges)
    npatch, patch = T.face_patches(faces)
    report["components_before"] = npatch
    removed_comp = 0
    removed_comp_faces = 0
    if npatch > 1 and min_component_fraction > 0:
        pv = _patch_vertex_counts(faces, patch, npatch)
        debris = pv < min_component_fraction * pv.max()
        drop = debris[patch] & ~protected[keep_f]
        if drop.any():
            removed_comp = int(np.unique(patch[drop]).size)
            removed_comp_faces = int(drop.sum())
            faces, face_ids = faces[~drop], face_ids[~drop]
    report["removed_debris_components"] = removed_comp
    report["removed_debris_faces"] = removed_comp_faces
    if faces.shape[0] == 0:
        raise MeshError(f"{name}: no faces left after repair (all were degenerate, duplicate or debris)")

    # 6. unreferenced vertices
    keep_v = T.referenced_mask(faces, n_in)
    return _finish(mesh, v_in, faces, face_ids, keep_v, rep, merged, report,
                   split=split_non_manifold_vertices, orient=orient)


def _finish(mesh: Mesh, v_in: np.ndarray, faces: np.ndarray | None, face_ids: np.ndarray, keep_v: np.ndarray,
            rep: np.ndarray, merged: np.ndarray, report: dict[str, Any], *, split: bool = True,
            orient: bool = True) -> RepairResult:
    n_in = v_in.shape[0]
    vertex_map = np.flatnonzero(keep_v).astype(np.int64)
    new_index = np.full(n_in, -1, dtype=np.int64)
    new_index[vertex_map] = np.arange(vertex_map.size)
    # input -> repaired: itself, its representative, or the nearest kept vertex
    target = new_index[rep]
    lost = target < 0
    removed = lost.copy()
    if lost.any():
        _, nearest = cKDTree(v_in[vertex_map]).query(v_in[lost])
        target[lost] = nearest
    # a merged vertex whose representative is kept is "merged", not "removed"
    report["removed_vertices"] = int(removed.sum())
    report["removed_unreferenced_vertices"] = 0 if faces is None else int(
        (~T.referenced_mask(mesh.faces, n_in)).sum())
    vertices = v_in[vertex_map]
    out_faces = None
    if faces is not None:
        out_faces = new_index[faces]
        added = 0
        split_vertices = 0
        if split:
            fans = T.vertex_fans(out_faces)
            corner_vertex = out_faces.reshape(-1)
            fan_vertex = corner_vertex[fans.first_corner]
            nfan = np.bincount(fan_vertex, minlength=vertices.shape[0])
            multi = nfan[fan_vertex] > 1
            if multi.any():
                # the fan with the lowest corner keeps the vertex; later fans get copies
                fan_order = np.argsort(fans.first_corner, kind="stable")
                fv_sorted = fan_vertex[fan_order]
                seen_first = np.zeros(fan_vertex.size, dtype=bool)
                _, first_pos = np.unique(fv_sorted, return_index=True)
                seen_first[fan_order[first_pos]] = True
                extra = np.flatnonzero(~seen_first)
                extra = extra[np.argsort(fans.first_corner[extra], kind="stable")]
                new_ids = vertices.shape[0] + np.arange(extra.size)
                fan_target = fan_vertex.copy()
                fan_target[extra] = new_ids
                out_faces = fan_target[fans.label].reshape(-1, 3)
                vertex_map = np.concatenate([vertex_map, vertex_map[fan_vertex[extra]]])
                vertices = v_in[vertex_map]
                added = int(extra.size)
                split_vertices = int(np.unique(fan_vertex[extra]).size)
        report["split_non_manifold_vertices"] = split_vertices
        report["added_vertices"] = added
        flipped = 0
        residual = 0
        if orient:
            flip, residual = _orient(vertices, out_faces)
            if flip.any():
                out_faces = np.where(flip[:, None], out_faces[:, [0, 2, 1]], out_faces)
                flipped = int(flip.sum())
        report["flipped_faces"] = flipped
        report["non_orientable_edges"] = int(residual)
        topo = T.edge_topology(out_faces)
        report["remaining_non_manifold_edges"] = int(topo.non_manifold.sum())
    unchanged = (
        vertex_map.size == n_in and np.array_equal(vertex_map, np.arange(n_in))
        and (faces is None or (face_ids.size == mesh.num_faces and np.array_equal(out_faces, mesh.faces)))
    )
    report["changed"] = not unchanged
    report["output"] = {"vertices": int(vertex_map.size), "faces": 0 if out_faces is None else int(len(out_faces))}
    if unchanged:
        out_mesh = mesh
    else:
        out_mesh = Mesh(vertices, out_faces, mesh.source)
    return RepairResult(
        mesh=out_mesh,
        vertex_map=vertex_map.astype(np.int64),
        input_to_repaired=target.astype(np.int64),
        removed=removed,
        face_map=face_ids.astype(np.int64),
        report=report,
    )
