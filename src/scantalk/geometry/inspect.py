"""What a mesh is, what is wrong with it, and what repair would change (``scantalk inspect``).

:func:`inspect_mesh` returns a JSON-serialisable dict; :func:`format_report` renders it as
text. Heuristics, all documented here:

* **units**: the largest bounding-box extent is compared with a head's size (about 0.25 m);
  the unit among metres, centimetres and millimetres that brings it closest (in log scale)
  wins: ~0.2 -> "m", ~20 -> "cm", ~200 -> "mm". ``scale_to_metres`` is the factor to apply.
  When even the best unit is more than a factor 4 away from a head, the guess is "unknown".
* **components**: sets of faces connected through edges (a debris island, or a bit hanging
  on the surface by one vertex, is its own component), with their vertex and face counts.
* **mouth opening**: the mesh is assumed to be roughly in the VOCA frame (x left-right,
  y up, face looking +z, in any units). A boundary loop is a likely mouth opening when it
  is not the loop with the longest perimeter (that is the neck or the back of the head),
  lies in the lower (y below the bounding-box centre + 5%), front (z above the centre) part,
  on the midline (x within 10% of the width from the centre), and spans 10-50% of the
  width. Eye openings (off the midline, above) and the neck are rejected. A mesh in another
  frame (e.g. camera space, rotated) can get a false "no": the candidate loops are listed.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from scantalk.errors import MeshError
from scantalk.geometry import topology as T
from scantalk.geometry.mesh import Mesh

__all__ = ["inspect_mesh", "format_report", "guess_units"]

_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
_HEAD_SIZE_M = 0.25


def guess_units(vertices: np.ndarray) -> dict[str, Any]:
    """Units guess from the largest bounding-box extent (see the module docstring)."""
    v = np.asarray(vertices, dtype=np.float64)
    size = float(np.max(v.max(axis=0) - v.min(axis=0))) if v.size else 0.0
    if not size > 0:
        return {"guess": "unknown", "largest_extent": size, "scale_to_metres": None,
                "reason": "all vertices coincide"}
    best, best_err = "unknown", math.inf
    for unit, factor in _UNITS.items():
        err = abs(math.log10(size * factor / _HEAD_SIZE_M))
        if err < best_err:
            best, best_err = unit, err
    if best_err > math.log10(4.0):
        return {"guess": "unknown", "largest_extent": size, "scale_to_metres": None,
                "reason": f"largest extent {size:.4g} is not head-sized in m, cm or mm"}
    metres = size * _UNITS[best]
    return {"guess": best, "largest_extent": size, "scale_to_metres": _UNITS[best],
            "reason": f"largest extent {size:.4g} {best} = {metres:.3g} m, head-sized"}


def _components(faces: np.ndarray) -> dict[str, Any]:
    n, patch = T.face_patches(faces)
    if n == 0:
        return {"count": 0, "vertices": [], "faces": []}
    nfaces = np.bincount(patch, minlength=n)
    m = int(faces.max()) + 1
    key = np.unique(np.repeat(patch, 3) * m + faces.reshape(-1))
    nverts = np.bincount(key // m, minlength=n)
    order = np.lexsort((-nfaces, -nverts))
    return {"count": int(n), "vertices": nverts[order].astype(int).tolist(),
            "faces": nfaces[order].astype(int).tolist()}


def _loops(vertices: np.ndarray, faces: np.ndarray) -> list[dict[str, Any]]:
    bedges, lab, n = T.boundary_edge_groups(faces)
    if n == 0:
        return []
    lengths = np.linalg.norm(vertices[bedges[:, 0]] - vertices[bedges[:, 1]], axis=1)
    per = np.bincount(lab, weights=lengths, minlength=n)
    count = np.bincount(lab, minlength=n)
    out = []
    order = np.argsort(lab, kind="stable")
    bounds = np.searchsorted(lab[order], np.arange(n + 1))
    for c in range(n):
        vids = np.unique(bedges[order[bounds[c]:bounds[c + 1]]])
        pts = vertices[vids]
        out.append({"edges": int(count[c]), "perimeter": float(per[c]),
                    "centroid": pts.mean(axis=0).tolist(),
                    "extent": (pts.max(axis=0) - pts.min(axis=0)).tolist(),
                    "simple": bool(vids.size == count[c])})
    out.sort(key=lambda d: -d["perimeter"])
    return out


def _mouth(vertices: np.ndarray, loops: list[dict[str, Any]]) -> dict[str, Any]:
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    size = np.maximum(hi - lo, np.finfo(float).tiny)
    centre = (lo + hi) / 2.0
    if len(loops) < 2:
        reason = "no boundary loops: closed surface, lips closed" if not loops else \
            "only one boundary loop (the outer one): lips closed"
        return {"likely": False, "loop": None, "reason": reason, "candidates": []}
    candidates = []
    for i, loop in enumerate(loops[1:], start=1):
        rel = (np.asarray(loop["centroid"]) - centre) / size
        width = loop["extent"][0] / size[0]
        checks = {"midline": abs(rel[0]) < 0.10, "lower": rel[1] < 0.05, "front": rel[2] > 0.0,
                  "size": 0.10 <= width <= 0.50}
        candidates.append({"loop": i, "edges": loop["edges"], "relative_position": np.round(rel, 3).tolist(),
                           "relative_width": round(float(width), 3),
                           "passes": [k for k, ok in checks.items() if ok]})
        if all(checks.values()):
            return {"likely": True, "loop": i, "edges": loop["edges"], "perimeter": loop["perimeter"],
                    "reason": "a mouth-sized boundary loop on the midline in the lower front of the face "
                              "(assuming y up, face towards +z)", "candidates": candidates}
    return {"likely": False, "loop": None,
            "reason": "no inner boundary loop of mouth size on the midline in the lower front (assuming y up, "
                      "face towards +z): lips closed, or the mesh is in another frame",
            "candidates": candidates}


def find_mouth_opening(vertices: np.ndarray, faces: np.ndarray) -> dict[str, Any]:
    """Whether the mesh has a mouth opening (a mouth-sized inner boundary loop on the midline in the
    lower front; assumes y up, face towards +z): ``{"likely", "loop", "reason", "candidates", ...}``."""
    return _mouth(np.asarray(vertices, dtype=np.float64), _loops(np.asarray(vertices, dtype=np.float64),
                                                                  np.asarray(faces, dtype=np.int64)))


def inspect_mesh(mesh: Mesh, *, repair: bool = True) -> dict[str, Any]:
    """Counts, defects, units and mouth-opening guess of ``mesh``; JSON-serialisable.

    Args:
        mesh: a mesh or point cloud, any units.
        repair: also run :func:`scantalk.geometry.repair.repair_mesh` and summarise what it
            would change (key ``"repair"``).

    Returns:
        a dict with ``vertices``, ``faces``, ``point_cloud``, ``bbox``, ``units``,
        ``components``, ``boundary_loops``, ``mouth_opening``, ``non_manifold_edges``,
        ``non_manifold_vertices``, ``unreferenced_vertices``, ``duplicate_vertices``,
        ``degenerate_faces``, ``duplicate_faces``, ``orientation``, ``warnings`` and ``repair``.
    """
    from scantalk.geometry.repair import _cluster_duplicates, repair_mesh

    v = mesh.vertices
    finite = bool(np.isfinite(v).all())
    lo = v.min(axis=0) if finite else np.nanmin(v, axis=0)
    hi = v.max(axis=0) if finite else np.nanmax(v, axis=0)
    info: dict[str, Any] = {
        "file": str(mesh.source) if mesh.source is not None else None,
        "vertices": mesh.num_vertices,
        "faces": mesh.num_faces,
        "point_cloud": mesh.is_point_cloud,
        "bbox": {"min": lo.tolist(), "max": hi.tolist(), "size": (hi - lo).tolist(),
                 "diagonal": float(np.linalg.norm(hi - lo))},
        "units": guess_units(v[np.isfinite(v).all(axis=1)]),
    }
    warnings: list[str] = []
    if not finite:
        warnings.append("some vertices have NaN or infinite coordinates")
    diag = info["bbox"]["diagonal"]
    dup_rep = _cluster_duplicates(v, 1e-7 * diag) if finite else np.arange(mesh.num_vertices)
    info["duplicate_vertices"] = int(np.sum(dup_rep != np.arange(mesh.num_vertices)))
    if mesh.is_point_cloud:
        info.update({"components": {"count": 0, "vertices": [], "faces": []}, "boundary_loops": {"count": 0,
                     "edges": [], "perimeters": []}, "mouth_opening": {"likely": False, "loop": None,
                     "reason": "point cloud: no surface", "candidates": []}, "non_manifold_edges": 0,
                     "non_manifold_vertices": 0, "unreferenced_vertices": 0, "degenerate_faces": 0,
                     "duplicate_faces": 0, "orientation": {"consistent": None, "inconsistent_edges": 0}})
        warnings.append("point cloud: operators will use the robust point-cloud Laplacian")
    else:
        f = mesh.faces
        topo = T.edge_topology(f)
        info["components"] = _components(f)
        loops = _loops(v, f)
        info["boundary_loops"] = {"count": len(loops), "edges": [lp["edges"] for lp in loops],
                                  "perimeters": [lp["perimeter"] for lp in loops]}
        info["mouth_opening"] = _mouth(v, loops)
        info["non_manifold_edges"] = int(topo.non_manifold.sum())
        info["non_manifold_vertices"] = int(T.non_manifold_vertices(f, mesh.num_vertices, topo).size)
        info["unreferenced_vertices"] = int((~T.referenced_mask(f, mesh.num_vertices)).sum())
        repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
        areas = T.face_areas(v, f)
        info["degenerate_faces"] = int(np.sum(repeated | (areas <= 1e-10 * _longest2(v, f))))
        info["duplicate_faces"] = int(f.shape[0] - np.unique(T.face_keys(f)).shape[0])
        bad = T.inconsistent_edges(f, topo)
        info["orientation"] = {"consistent": bad == 0, "inconsistent_edges": bad}
        if mesh.num_faces < 4 or mesh.num_vertices < 16:
            warnings.append(f"very small mesh ({mesh.num_vertices} vertices, {mesh.num_faces} faces): too few "
                            "for DiffusionNet operators")
        if info["components"]["count"] > 1:
            warnings.append(f"{info['components']['count']} components")
        if not info["mouth_opening"]["likely"]:
            warnings.append("no mouth opening found: the lips can move but not part")
    if info["units"]["guess"] not in ("m", "unknown"):
        warnings.append(f"units look like {info['units']['guess']}: scale by {info['units']['scale_to_metres']} "
                        "to metres (the model works in metres)")
    elif info["units"]["guess"] == "unknown":
        warnings.append("units unknown: the mesh is not head-sized in m, cm or mm")
    if repair and finite:
        try:
            res = repair_mesh(mesh)
        except MeshError as exc:
            info["repair"] = {"changed": None, "output": None, "steps": {}, "error": str(exc)}
            warnings.append(f"repair fails: {exc}")
        else:
            summary = {k: val for k, val in res.report.items()
                       if k not in ("parameters", "input", "output", "changed", "components_before")
                       and val not in (0, False)}
            info["repair"] = {"changed": res.changed, "output": res.report["output"], "steps": summary}
    elif repair:
        info["repair"] = {"changed": None, "output": None, "steps": {},
                          "error": "repair needs finite coordinates"}
    info["warnings"] = warnings
    return info


def _longest2(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return np.max(np.stack([((b - a) ** 2).sum(1), ((c - b) ** 2).sum(1), ((a - c) ** 2).sum(1)], 1), axis=1)


def format_report(info: dict[str, Any]) -> str:
    """Human-readable text of an :func:`inspect_mesh` result."""
    lines = []
    lines.append(f"mesh: {info.get('file') or '<array>'}")
    kind = "point cloud" if info["point_cloud"] else "triangle mesh"
    lines.append(f"  {kind}: {info['vertices']} vertices, {info['faces']} faces")
    b = info["bbox"]
    size = " x ".join(f"{s:.4g}" for s in b["size"])
    u = info["units"]
    lines.append(f"  bounding box: {size} (diagonal {b['diagonal']:.4g}); units: {u['guess']} ({u['reason']})")
    if not info["point_cloud"]:
        c = info["components"]
        sizes = ", ".join(str(x) for x in c["vertices"][:8]) + (" ..." if c["count"] > 8 else "")
        lines.append(f"  components: {c['count']} (vertices: {sizes})")
        bl = info["boundary_loops"]
        lens = ", ".join(str(x) for x in bl["edges"][:8]) + (" ..." if bl["count"] > 8 else "")
        lines.append(f"  boundary loops: {bl['count']}" + (f" (edges: {lens})" if bl["count"] else ""))
        mo = info["mouth_opening"]
        lines.append(f"  mouth opening: {'likely' if mo['likely'] else 'not found'} ({mo['reason']})")
        lines.append(f"  non-manifold edges: {info['non_manifold_edges']}, non-manifold vertices: "
                     f"{info['non_manifold_vertices']}")
        lines.append(f"  unreferenced vertices: {info['unreferenced_vertices']}, duplicate vertices: "
                     f"{info['duplicate_vertices']}, degenerate faces: {info['degenerate_faces']}, "
                     f"duplicate faces: {info['duplicate_faces']}")
        o = info["orientation"]
        lines.append(f"  orientation: {'consistent' if o['consistent'] else 'INCONSISTENT'}"
                     + ("" if o["consistent"] else f" ({o['inconsistent_edges']} edges)"))
    else:
        lines.append(f"  duplicate points: {info['duplicate_vertices']}")
    rep = info.get("repair")
    if rep is not None:
        if rep.get("changed") is None:
            lines.append(f"  repair: not possible ({rep.get('error')})")
        elif not rep["changed"]:
            lines.append("  repair: nothing to change")
        else:
            steps = ", ".join(f"{k.replace('_', ' ')}: {v}" for k, v in rep["steps"].items() if k != "changed")
            out = rep["output"]
            lines.append(f"  repair would give {out['vertices']} vertices, {out['faces']} faces ({steps})")
    for w in info.get("warnings", []):
        lines.append(f"  warning: {w}")
    return "\n".join(lines)
