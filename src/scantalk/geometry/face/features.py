"""Nose, mouth and lips of a face mesh in the model frame (metres, y up, looking +z).

Every finder here assumes the mesh is already in the model frame: run
:func:`scantalk.geometry.face.pose.estimate_pose` (or ``scantalk.geometry.align``) first.

* :func:`nose_tip`: the front-most point near the midline between the mouth and the eyes;
* :func:`face_likeness`: how far that nose stands out of the cheeks (faces: 2-4 cm; a sphere or
  a plane: under 1 cm);
* :func:`locate_mouth`, in order of preference:

  1. the **mouth opening**: among ALL boundary loops (one meaning:
     :func:`scantalk.geometry.topology.boundary_loops`), one 2-11 cm wide, flatter than tall,
     centred on the nose, 1-7 cm below it and in front: the outer border of a mask and the neck
     are wider, eye openings lie above the nose. A mesh whose only boundary loop is the mouth
     slit (a closed sculpted bust) is found like any other;
  2. **landmarks** (iBUG-68 vertex ids: 48/54 corners, 62/66 inner lip centres) when given;
  3. the **lip contact line** of a closed mouth: in vertical sections across the mouth, the
     grooves between a bulge above and one below; the line is the chain of one groove per section
     that is deepest, between the most forward bulges, near where lips meet below the nose and
     smooth across the mouth (:func:`lip_line`).

  The opening loop is split at its left- and right-most points into the upper and lower lip
  (which is which is judged from the surface a few edge rings away from the rims).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from scantalk.errors import MeshError
from scantalk.geometry.face.surface import plane_section
from scantalk.geometry.topology import boundary_loops, edge_length_graph

__all__ = [
    "MouthFrame",
    "face_likeness",
    "lip_line",
    "locate_mouth",
    "mouth_opening_loop",
    "nose_tip",
    "nose_tip_index",
]

_MOUTH_WIDTH_M = (0.02, 0.11)
_BELOW_NOSE_M = (0.01, 0.075)


@dataclass
class MouthFrame:
    """Where the mouth is: ``centre`` (3,), ``half_width`` (m), corner vertex ids, and the lip arcs.

    ``upper`` / ``lower`` are vertex ids along the upper / lower lip (sorted left to right, corners
    excluded); ``has_opening`` says whether they come from a real mouth-opening loop; ``method`` is
    ``"opening"``, ``"landmarks"`` or ``"lip-line"``; ``loop`` the opening's vertex ids (or None);
    ``lip_contact`` where the lips meet at the midline seen from the front (the rig's jaw pivot
    is placed from ``centre``, which on FLAME lies inside the mouth).
    """

    centre: np.ndarray
    half_width: float
    corners: tuple[int, int]
    upper: np.ndarray
    lower: np.ndarray
    has_opening: bool
    method: str
    loop: np.ndarray | None = None
    lip_contact: np.ndarray | None = None  # (3,) where the lips meet at the midline, seen from the front

    def __post_init__(self) -> None:
        if self.lip_contact is None:
            self.lip_contact = np.asarray(self.centre, dtype=np.float64).copy()

    def to_json(self) -> dict:
        return {"centre": [round(float(c), 6) for c in self.centre], "half_width": round(self.half_width, 6),
                "corners": [int(c) for c in self.corners], "upper": [int(i) for i in self.upper],
                "lower": [int(i) for i in self.lower], "has_opening": self.has_opening, "method": self.method}

    def centre_pair(self, vertices: np.ndarray) -> tuple[int, int]:
        """(upper, lower) lip vertex ids nearest the mouth's mid-line (for measuring the lip gap)."""
        xu = np.abs(vertices[self.upper, 0] - self.centre[0])
        xl = np.abs(vertices[self.lower, 0] - self.centre[0])
        return int(self.upper[np.argmin(xu)]), int(self.lower[np.argmin(xl)])


def nose_tip_index(vertices: np.ndarray, candidates: np.ndarray | None = None) -> int:
    """Vertex id of the nose tip: the front-most (max z) vertex where a nose is in the model frame
    (|x| < 3 cm, -6 cm < y < 4 cm); else the front-most vertex in the middle third of the width
    within 5 cm of the bounding box's mid-height; else the front-most vertex."""
    v = np.asarray(vertices, dtype=np.float64)
    idx = np.arange(len(v)) if candidates is None else np.asarray(candidates, dtype=np.int64)
    if idx.size == 0:
        raise MeshError("no vertices to find a nose on")
    p = v[idx]
    near = (np.abs(p[:, 0]) < 0.03) & (p[:, 1] > -0.06) & (p[:, 1] < 0.04)
    if not near.any():
        lo, hi = p.min(axis=0), p.max(axis=0)
        c = 0.5 * (lo + hi)
        near = (np.abs(p[:, 0] - c[0]) < (hi[0] - lo[0]) / 6) & (np.abs(p[:, 1] - c[1]) < 0.05)
    sel = idx[near] if near.any() else idx
    return int(sel[np.argmax(v[sel, 2])])


def nose_tip(vertices: np.ndarray) -> np.ndarray:
    """(3,) position of :func:`nose_tip_index`."""
    v = np.asarray(vertices, dtype=np.float64)
    return v[nose_tip_index(v)]


def face_likeness(model_vertices: np.ndarray) -> dict[str, float | bool]:
    """How much the front of a mesh in the model frame looks like a face.

    The nose prominence: along the midline (|x - nose x| < 1 cm), in 1 cm height bins, how far the
    front-most midline point stands out of the front-most cheek points 3.5 cm to either side (bins
    whose cheeks lie more than 5 cm behind the front are ignored). Faces measured: 2.4-3.5 cm
    (FLAME, BIWI, Multiface, ARKit, MediaPipe, SFM, scans, a stylised head); a head-sized sphere:
    under 1 cm; a plane: 0. ``looks_like_face`` when above 1.5 cm.
    """
    v = np.asarray(model_vertices, dtype=np.float64)
    cx = float(nose_tip(v)[0])
    front = float(v[:, 2].max())
    bins = np.floor(v[:, 1] / 0.01).astype(np.int64)
    mid = np.abs(v[:, 0] - cx) < 0.01
    left = np.abs(v[:, 0] - cx + 0.035) < 0.008
    right = np.abs(v[:, 0] - cx - 0.035) < 0.008
    best = 0.0
    keys = np.unique(bins[mid])
    zmax = {}
    for name, m in (("mid", mid), ("left", left), ("right", right)):
        z = np.full(keys.size, -np.inf)
        pos = np.searchsorted(keys, bins[m])
        ok = (pos < keys.size) & (keys[np.minimum(pos, keys.size - 1)] == bins[m])
        np.maximum.at(z, pos[ok], v[m, 2][ok])
        zmax[name] = z
    cheek = 0.5 * (zmax["left"] + zmax["right"])
    valid = np.isfinite(cheek) & np.isfinite(zmax["mid"]) & (cheek >= front - 0.05)
    if valid.any():
        best = float(np.max(zmax["mid"][valid] - cheek[valid]))
    best = max(best, 0.0)
    return {"nose_prominence_m": best, "looks_like_face": bool(best > 0.015)}


def mouth_opening_loop(vertices: np.ndarray, faces: np.ndarray, nose: np.ndarray | None = None, *,
                       loops: list[np.ndarray] | None = None) -> np.ndarray | None:
    """The boundary loop (ordered vertex ids) that is the mouth opening, or None (see the module docstring).

    ``loops``: the mesh's boundary loops when already known (they do not depend on the pose)."""
    v = np.asarray(vertices, dtype=np.float64)
    nose = nose_tip(v) if nose is None else nose
    expected = nose + np.array([0.0, -0.035, -0.015])
    best: tuple[float, np.ndarray] | None = None
    for loop in boundary_loops(faces) if loops is None else loops:
        if len(loop) < 6:
            continue
        p = v[loop]
        w = float(np.ptp(p[:, 0]))
        h = float(np.ptp(p[:, 1]))
        c = p.mean(0)
        below = nose[1] - c[1]
        if not (_MOUTH_WIDTH_M[0] <= w <= _MOUTH_WIDTH_M[1]) or h > 0.6 * w:
            continue
        if abs(c[0] - nose[0]) > max(0.2 * w, 0.006) or not (_BELOW_NOSE_M[0] <= below <= _BELOW_NOSE_M[1]):
            continue
        if not nose[2] - 0.07 <= c[2] <= nose[2] + 0.005:  # the lips never stand in front of the nose tip
            continue
        score = -float(np.linalg.norm((c - expected) * np.array([1.0, 1.0, 0.3])))
        if best is None or score > best[0]:
            best = (score, loop)
    return None if best is None else best[1]


def _ring_mean_y(v: np.ndarray, faces: np.ndarray, arc: np.ndarray, loop: np.ndarray, rings: int = 4) -> float:
    """Mean height of the vertices within ``rings`` edge-rings of ``arc`` (loop vertices excluded)."""
    n = len(v)
    f = faces
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    adj = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    reach = np.zeros(n, bool)
    reach[arc] = True
    for _ in range(rings):
        reach = reach | (adj @ reach.astype(np.float64) > 0)
    reach[loop] = False
    return float(v[reach, 1].mean()) if reach.any() else float(v[arc, 1].mean())


def _split_arcs(v: np.ndarray, loop: np.ndarray, faces: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    xs = v[loop, 0]
    i0, i1 = int(np.argmin(xs)), int(np.argmax(xs))
    n = len(loop)
    a = loop[(i0 + 1 + np.arange((i1 - i0 - 1) % n)) % n]
    b = loop[(i1 + 1 + np.arange((i0 - i1 - 1) % n)) % n]
    if len(a) == 0 or len(b) == 0:
        raise MeshError("mouth loop has no upper or lower lip")
    # which side is the upper lip: judged by the surface each rim belongs to (a few rings away from
    # the opening), not by the rims themselves, which can cross when the upper lip overhangs
    if faces is not None:
        a_up = _ring_mean_y(v, faces, a, loop) >= _ring_mean_y(v, faces, b, loop)
    else:
        a_up = v[a, 1].mean() >= v[b, 1].mean()
    upper, lower = (a, b) if a_up else (b, a)
    upper = upper[np.argsort(v[upper, 0], kind="stable")]
    lower = lower[np.argsort(v[lower, 0], kind="stable")]
    return upper, lower, (int(loop[i0]), int(loop[i1]))


def locate_mouth(vertices: np.ndarray, faces: np.ndarray | None, landmarks68: np.ndarray | None = None,
                 *, name: str = "<mesh>") -> MouthFrame:
    """Find the mouth of a face in the model frame (see the module docstring for the methods).

    Args:
        vertices: (V, 3) model-frame positions (metres).
        faces: (F, 3) triangles, or None (a point cloud: lip line only).
        landmarks68: optional (68,) vertex ids of the iBUG-68 landmarks (used when there is no opening).
        name: the mesh's name for error messages.

    Raises:
        MeshError: when no mouth can be found.
    """
    v = np.asarray(vertices, dtype=np.float64)
    nose = nose_tip(v)
    loop = mouth_opening_loop(v, faces, nose) if faces is not None and len(faces) else None
    if loop is not None:
        upper, lower, corners = _split_arcs(v, loop, faces)
        centre = 0.5 * (v[corners[0]] + v[corners[1]])
        centre[1] = 0.5 * (v[upper, 1].mean() + v[lower, 1].mean())
        centre[2] = max(v[upper, 2].max(), v[lower, 2].max())
        # where the lips meet, seen from the front: the front-most surface at the mouth's centre
        # (FLAME's opening loop lies inside the mouth, behind rolled-in lips)
        contact = _midline_contact(v, faces, centre, nose)
        hw = 0.5 * float(v[corners[1], 0] - v[corners[0], 0])
        return MouthFrame(centre, hw, corners, upper, lower, True, "opening", loop, contact)
    if landmarks68 is not None:
        lm = np.asarray(landmarks68, dtype=np.int64).reshape(-1)
        if lm.shape[0] != 68 or lm.min() < 0 or lm.max() >= len(v):
            raise MeshError(f"{name}: landmarks68 must be 68 vertex ids < {len(v)}")
        corners = (int(lm[48]), int(lm[54]))
        upper = lm[[61, 62, 63]]
        lower = lm[[67, 66, 65]]
        upper = upper[np.argsort(v[upper, 0], kind="stable")]
        lower = lower[np.argsort(v[lower, 0], kind="stable")]
        centre = 0.5 * (v[corners[0]] + v[corners[1]])
        centre[1] = 0.5 * (v[lm[62], 1] + v[lm[66], 1])
        centre[2] = max(v[lm[62], 2], v[lm[66], 2])
        return MouthFrame(centre, 0.5 * float(v[corners[1], 0] - v[corners[0], 0]), corners, upper, lower,
                          False, "landmarks")
    line = lip_line(v, nose, faces)
    if line is None:
        raise MeshError(f"{name}: cannot locate the mouth (no opening, no landmarks, no lip groove below "
                        f"the nose); is the mesh in the model frame (metres, y up, +z front)?")
    hw = 0.025
    centre = np.array([nose[0], float(np.median(v[line, 1])), float(v[line, 2].max())])
    return MouthFrame(centre, hw, (int(line[0]), int(line[-1])), line[1:-1], line[1:-1], False, "lip-line")


def _midline_contact(v: np.ndarray, faces: np.ndarray, centre: np.ndarray, nose: np.ndarray,
                     reach: float = 0.012, bin_m: float = 0.0005) -> np.ndarray:
    """Where the lips meet on the midline, seen from the front, near an opening loop's ``centre``.

    The surface's section by the plane x = centre x gives the front-most depth z(y) within
    ``reach`` of the loop's height; the contact is the deepest point of that profile between the
    upper and the lower lip's bulges (an open mouth: the gap between them). The opening loop itself
    can lie well behind and below it (FLAME's lips roll into the mouth)."""
    sec = plane_section(v, faces, np.array([1.0, 0.0, 0.0]), float(centre[0]), bin_m)
    sec = sec[(np.abs(sec[:, 1] - centre[1]) < reach + 0.006) & (sec[:, 2] > nose[2] - 0.05) & (sec[:, 2] < nose[2])]
    fallback = np.array([centre[0], centre[1], centre[2]])
    if len(sec) < 10:
        return fallback
    edges = np.arange(centre[1] - reach - 0.006, centre[1] + reach + 0.006 + 1e-9, bin_m)
    b = np.clip(np.digitize(sec[:, 1], edges) - 1, 0, len(edges) - 2)
    prof = np.full(len(edges) - 1, -np.inf)
    np.maximum.at(prof, b, sec[:, 2])
    yc = 0.5 * (edges[:-1] + edges[1:])
    ok = np.isfinite(prof)
    if ok.sum() < 6:
        return fallback
    prof = np.interp(yc, yc[ok], prof[ok])
    smooth = np.convolve(np.pad(prof, 2, mode="edge"), np.ones(5) / 5, mode="valid")
    peaks = np.flatnonzero((smooth[1:-1] >= smooth[:-2]) & (smooth[1:-1] > smooth[2:])) + 1
    # adjacent bulges at least 3 mm apart; of the grooves between them, the one nearest the loop's height
    best: tuple[float, int] | None = None
    for a, b in pairwise(peaks):
        if (b - a) * bin_m < 0.003:
            continue
        k = a + int(np.argmin(smooth[a:b + 1]))
        if abs(yc[k] - centre[1]) > reach:
            continue
        dist = abs(yc[k] - centre[1])
        if best is None or dist < best[0]:
            best = (dist, k)
    if best is None:
        return fallback
    k = best[1]
    return np.array([centre[0], yc[k], max(float(prof[k]), float(centre[2]))])


_LINE_SKIP_COST = 2.0     # per column the lip line leaves out (in the same units as the groove cost)
_LINE_STEP_M = 0.0015     # the line's rise between neighbouring columns is penalised on this scale
_LINE_MAX_STEP_M = 0.005  # ... and not allowed beyond this
_LINE_PRIOR = (-0.040, 0.010)  # where lips meet below the nose tip (m; mean, scale) on the faces we know


def _front_profile(v: np.ndarray, faces: np.ndarray | None, x: float, nose: np.ndarray, edges: np.ndarray
                   ) -> np.ndarray | None:
    """Front-most depth z per height bin of the surface's section by the plane at ``x`` (the
    vertices within 3 mm of it for a point cloud), gaps interpolated, lightly smoothed; or None."""
    if faces is not None and len(faces):
        pts = plane_section(v, faces, np.array([1.0, 0.0, 0.0]), float(x), float(edges[1] - edges[0]))
    else:
        pts = v[np.abs(v[:, 0] - x) < 0.003]
    pts = pts[(pts[:, 1] > edges[0]) & (pts[:, 1] < edges[-1]) & (pts[:, 2] > nose[2] - 0.05)]
    if len(pts) < 6:
        return None
    b = np.clip(np.digitize(pts[:, 1], edges) - 1, 0, len(edges) - 2)
    prof = np.full(len(edges) - 1, -np.inf)
    np.maximum.at(prof, b, pts[:, 2])
    ok = np.isfinite(prof)
    if ok.mean() < 0.5:
        return None
    yc = 0.5 * (edges[:-1] + edges[1:])
    prof = np.interp(yc, yc[ok], prof[ok])
    return np.convolve(np.pad(prof, 1, mode="edge"), np.ones(3) / 3, mode="valid")


def _grooves(prof: np.ndarray, bin_m: float, reach_m: float = 0.006) -> list[tuple[int, float, float]]:
    """(bin, depth m, forwardness m) of each groove of a front profile: a local minimum with a
    bulge within ``reach_m`` above and below it; depth below the lower of the two bulges,
    forwardness the lower bulge's z."""
    w = max(1, round(reach_m / bin_m))
    out = []
    for k in np.flatnonzero((prof[1:-1] <= prof[:-2]) & (prof[1:-1] < prof[2:])) + 1:
        lo, hi = prof[max(0, k - w):k], prof[k + 1:k + 1 + w]
        if len(lo) == 0 or len(hi) == 0:
            continue
        bulge = min(float(lo.max()), float(hi.max()))
        depth = bulge - float(prof[k])
        if depth > 0.0002:
            out.append((int(k), depth, bulge))
    return out


def lip_line(v: np.ndarray, nose: np.ndarray, faces: np.ndarray | None = None, half_width: float = 0.030,
             columns: int = 13) -> np.ndarray | None:
    """Vertex ids along the lip contact line of a closed mouth, left to right, or None.

    In each of ``columns`` vertical sections across the mouth (of the surface when ``faces`` is
    given, else of the vertices near the plane), the front-most depth z(y) is profiled in 0.5 mm
    bins between 1 and 7 cm below the nose tip; its grooves (a dip between a bulge above and one
    below) are the candidates. The line is the chain of one groove per column (columns may be left
    out at a cost) that is deepest, between the most forward bulges, nearest where lips usually
    meet below the nose, and smoothest from column to column (dynamic programming): one column
    alone mistakes the chin's or the nose's groove for the lips'. The chain must cross the midline.
    """
    bin_m = 0.0005
    edges = np.arange(nose[1] - 0.070, nose[1] - 0.010 + 1e-9, bin_m)
    if faces is not None and len(faces):  # only the faces around the mouth (the cost must not grow with the scan)
        c = v[faces].mean(axis=1)
        faces = faces[(np.abs(c[:, 0] - nose[0]) < half_width + 0.012) & (c[:, 1] > edges[0] - 0.012)
                      & (c[:, 1] < edges[-1] + 0.012) & (c[:, 2] > nose[2] - 0.06)]
    yc = 0.5 * (edges[:-1] + edges[1:])
    xs = np.linspace(nose[0] - half_width, nose[0] + half_width, columns)
    cands: list[list[tuple[float, float, float]]] = []  # per column: (y, z, cost)
    for x in xs:
        prof = _front_profile(v, faces, x, nose, edges)
        col: list[tuple[float, float, float]] = []
        if prof is not None:
            found = _grooves(prof, bin_m)
            if found:
                front = max(g[2] for g in found)
                for k, depth, bulge in found:
                    prior = (yc[k] - nose[1] - _LINE_PRIOR[0]) / _LINE_PRIOR[1]
                    cost = -min(depth, 0.004) / 0.001 + 0.5 * (front - bulge) / 0.001 + prior ** 2
                    col.append((float(yc[k]), float(prof[k]), cost))
        if col:  # relative to the column's best groove: a column is left out only for a rough step
            low = min(c[2] for c in col)
            col = [(y, z, u - low) for y, z, u in col]
        cands.append(col)
    # best chain: best[c][i] = lowest cost of a chain ending at candidate i of column c
    n = len(cands)
    best: list[np.ndarray] = []
    back: list[list[tuple[int, int] | None]] = []
    for c in range(n):
        bc = np.empty(len(cands[c]))
        bk: list[tuple[int, int] | None] = []
        for i, (y, _, u) in enumerate(cands[c]):
            top, arg = _LINE_SKIP_COST * c, None  # start here: the columns before are left out
            for p in range(c):
                for j, (yp, _, _) in enumerate(cands[p]):
                    dy = abs(y - yp)
                    if dy > _LINE_MAX_STEP_M * (c - p):
                        continue
                    cost = best[p][j] + (dy / ((c - p) * _LINE_STEP_M)) ** 2 + _LINE_SKIP_COST * (c - p - 1)
                    if cost < top:
                        top, arg = cost, (p, j)
            bc[i] = top + u
            bk.append(arg)
        best.append(bc)
        back.append(bk)
    end, total = None, np.inf
    for c in range(n):
        for i in range(len(cands[c])):
            t = best[c][i] + _LINE_SKIP_COST * (n - 1 - c)
            if t < total:
                end, total = (c, i), t
    chain = []
    while end is not None:
        chain.append(end)
        end = back[end[0]][end[1]]
    # the lips meet across the midline; a chain that skips the middle (the creases of closed eyes
    # either side of the nose, on a face seen upside down) is not a lip line
    if len(chain) < 3 or all(abs(c - n // 2) > 1 for c, _ in chain):
        return None
    picks = []  # per chosen column: vertices near its groove point, nearest first
    for c, i in chain[::-1]:
        y, z, _ = cands[c][i]
        target = np.array([xs[c], y, z])
        near = np.flatnonzero(np.abs(v[:, 0] - xs[c]) < 0.004)
        if near.size:
            d = np.linalg.norm(v[near] - target, axis=1)
            order = np.argsort(d, kind="stable")[:6]
            picks.append(near[order[d[order] < d[order[0]] + 0.003]])
    if len(picks) < 3:
        return None
    out = _same_side_chain(v, faces, picks) if faces is not None and len(faces) else [int(p[0]) for p in picks]
    arr = np.unique(np.asarray(out, dtype=np.int64))
    return arr[np.argsort(v[arr, 0], kind="stable")] if len(arr) >= 3 else None


def _same_side_chain(v: np.ndarray, faces: np.ndarray, picks: list[np.ndarray]) -> list[int]:
    """One vertex per column, the chain shortest along the surface: at a groove the nearest vertex
    can lie on either lip, and two on opposite lips are joined only around the inside of the mouth."""
    graph = edge_length_graph(v, faces)
    cost = [np.zeros(len(picks[0]))]
    back = []
    for a, b in pairwise(picks):
        reach = 3.0 * float(np.linalg.norm(v[a[0]] - v[b[0]])) + 0.005
        d = dijkstra(graph, indices=a, limit=reach)[:, b]  # (len a, len b), inf beyond reach
        total = cost[-1][:, None] + np.where(np.isfinite(d), d, 1.0)
        back.append(np.argmin(total, axis=0))
        cost.append(total.min(axis=0))
    k = int(np.argmin(cost[-1]))
    chain = [int(picks[-1][k])]
    for c in range(len(back) - 1, -1, -1):
        k = int(back[c][k])
        chain.append(int(picks[c][k]))
    return chain[::-1]
