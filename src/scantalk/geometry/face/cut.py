"""Cut a closed mouth open along its lip contact line, for the model's input only.

The default model learned to open a mouth through a slit (a boundary loop between the lips): most of
its training faces have one, the others are slit faces zipped shut and cut open by this module. On
a face without one (a raw scan, a remesh, a sculpted bust with closed lips) the upper and the
lower lip are joined by the surface, the surface operators couple them, and the model hardly
opens the mouth. :func:`cut_mouth_open` gives the model a slit instead: the edge path along the lip
contact line (:func:`~scantalk.geometry.face.features.lip_line`, joined by shortest edge paths,
loops erased) is split: each inner path vertex is duplicated, and the faces of its fan on the
lower side of the path (the fan split at the path's two edges there, so that a path that zigzags
between the lips is still cut cleanly) move to the copy. The
model predicts on the cut mesh; :meth:`MouthCut.merge` maps its displacements back to the user's
vertices (a path vertex moves by the mean of its two copies: the user's mesh keeps its topology,
so its lips stretch apart rather than separate). A cut is only used when our own mouth finder
then sees a proper mouth opening on it.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import numpy as np
from scipy.sparse.csgraph import dijkstra

from scantalk.geometry.face.features import lip_line, mouth_opening_loop, nose_tip
from scantalk.geometry.topology import edge_length_graph, vertex_fans

__all__ = ["MouthCut", "cut_mouth_open"]

#: a contact line that rises or falls more than this across the mouth is not one (two lips mixed up)
_MAX_LINE_RISE_M = 0.008


@dataclass(frozen=True)
class MouthCut:
    """The mesh the model sees and how to map its output back.

    Attributes:
        vertices: (V + K, 3) model-frame vertices: the input's, then the K duplicated path vertices.
        faces: (F, 3) the input's faces, those below the contact line re-pointed to the copies.
        source: (K,) input vertex id of each copy.
        num_vertices: V, the input's vertex count.
        path: the contact path's vertex ids (input ids, left to right).
    """

    vertices: np.ndarray
    faces: np.ndarray
    source: np.ndarray
    num_vertices: int
    path: np.ndarray

    def merge(self, displacement: np.ndarray) -> np.ndarray:
        """(..., V + K, 3) displacements on the cut mesh -> (..., V, 3) on the input's vertices."""
        d = np.asarray(displacement)
        out = d[..., : self.num_vertices, :].copy()
        out[..., self.source, :] = 0.5 * (out[..., self.source, :] + d[..., self.num_vertices:, :])
        return out

    @property
    def width_mm(self) -> float:
        """Left-to-right extent of the cut (mm)."""
        return 1000.0 * float(np.ptp(self.vertices[self.path, 0]))

    def describe(self) -> str:
        """What the cut does, for messages (after a verb such as "cut it open")."""
        return f"along the lip contact line for the model ({self.width_mm:.0f} mm); the lips stretch apart but do not separate"

    def to_dict(self) -> dict:
        return {"duplicated_vertices": int(self.source.size), "path_vertices": int(self.path.size),
                "width_mm": round(self.width_mm, 1)}


def _contact_path(v: np.ndarray, f: np.ndarray, line: np.ndarray) -> np.ndarray | None:
    """Shortest edge paths joining consecutive lip-line vertices, loops erased: one simple path (or None)."""
    graph = edge_length_graph(v, f)
    gaps = np.linalg.norm(np.diff(v[line], axis=0), axis=1)
    _, pred = dijkstra(graph, indices=line[:-1], return_predecessors=True, limit=4.0 * float(gaps.max()) + 1e-9)
    path = [int(line[0])]
    for k, (a, b) in enumerate(pairwise(line)):
        seg = [int(b)]
        while seg[-1] != int(a):
            p = int(pred[k, seg[-1]])
            if p < 0:
                return None
            seg.append(p)
        path += seg[::-1][1:]
    # the line's vertices sit on either lip, so consecutive shortest paths can double back: erase
    # the loops (the walk stays an edge path from the first line vertex to the last)
    simple: list[int] = []
    at: dict[int, int] = {}
    for p in path:
        if p in at:
            for q in simple[at[p] + 1:]:
                del at[q]
            del simple[at[p] + 1:]
        else:
            at[p] = len(simple)
            simple.append(p)
    return np.asarray(simple, dtype=np.int64)


def _fan_sides(f: np.ndarray, path: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]] | None:
    """For each inner vertex of an edge path, its incident faces left and right of the path: its fan
    split at the path's two edges there (:func:`~scantalk.geometry.topology.vertex_fans` with the
    path's edges cut); left is the side of the face that traverses the incoming edge forwards.
    None where a fan does not split in two (a boundary or non-manifold vertex, a degenerate face)."""
    inner = path[1:-1]
    near = np.flatnonzero(np.isin(f, inner).any(axis=1))  # the faces around the inner vertices
    tri = f[near]
    fans = vertex_fans(tri, split_at=np.stack([path[:-1], path[1:]], axis=1)).label.reshape(-1, 3)
    left: list[np.ndarray] = []
    right: list[np.ndarray] = []
    for a, p in zip(path[:-2], inner, strict=True):
        at = tri == p
        rows = np.flatnonzero(at.any(axis=1))
        if at[rows].sum() != len(rows):  # a degenerate face repeats p
            return None
        label = fans[rows][at[rows]]
        if len(np.unique(label)) != 2:
            return None
        # the face with the directed edge a -> p is on the left of the path
        fwd = ((tri[rows] == a) & (np.roll(tri[rows], -1, axis=1) == p)).any(axis=1)
        if fwd.sum() != 1:
            return None
        on_left = label == label[np.flatnonzero(fwd)[0]]
        left.append(near[rows[on_left]])
        right.append(near[rows[~on_left]])
    return left, right


def cut_mouth_open(vertices: np.ndarray, faces: np.ndarray) -> MouthCut | None:
    """The face cut open along its lip contact line, or None when it needs no cut or has no clear line.

    Args:
        vertices: (V, 3) model-frame positions (metres, y up, +z front).
        faces: (F, 3) triangles.

    Returns:
        None when the mesh already has a mouth opening, when no lip contact line is found, when the
        line is not level (its two ends more than 8 mm apart in height, or the path wanders), or when
        the cut does not yield a mouth opening; else the :class:`MouthCut`.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0 or mouth_opening_loop(v, f) is not None:
        return None
    line = lip_line(v, nose_tip(v), f)
    if line is None or float(np.ptp(v[line, 1])) > _MAX_LINE_RISE_M:
        return None
    # the edge graph of the faces around the line only (the cost must not grow with the scan)
    centroid = v[f].mean(axis=1)
    lo, hi = v[line].min(axis=0) - 0.015, v[line].max(axis=0) + 0.015
    path = _contact_path(v, f[((centroid[:, :2] > lo[:2]) & (centroid[:, :2] < hi[:2])).all(axis=1)], line)
    if path is None or len(path) < 4 or float(np.ptp(v[path, 1])) > _MAX_LINE_RISE_M:
        return None
    sides = _fan_sides(f, path)
    if sides is None:
        return None
    left, right = sides
    # the side whose faces lie lower is the lower lip: it moves to the copies
    y = centroid[:, 1]
    lower_left = np.mean([y[fs].mean() for fs in left]) < np.mean([y[fs].mean() for fs in right])
    moving = left if lower_left else right
    split = path[1:-1]
    new_faces = f.copy()
    for k, (p, fs) in enumerate(zip(split, moving, strict=True)):
        rows = new_faces[fs]
        new_faces[fs] = np.where(rows == p, len(v) + k, rows)
    new_vertices = np.concatenate([v, v[split]])
    if mouth_opening_loop(new_vertices, new_faces) is None:
        return None
    return MouthCut(new_vertices, new_faces, split, len(v), path)
