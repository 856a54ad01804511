"""What a mesh is, what is wrong with it, and what repair would change (``scantalk inspect``).

:func:`inspect_mesh` returns a JSON-serialisable dict; :func:`format_report` renders it as
text. Heuristics, all documented here:

* **units**: one rule with the pipeline (:func:`scantalk.geometry.face.guess_units`): a largest
  extent of 0.1-1 means metres, 10-100 centimetres, 100-1000 millimetres, else "unknown";
* **pose**: the alignment ``scantalk animate`` would use (:func:`scantalk.geometry.align.estimate_alignment`
  with the pose fit): where the face looks and which way is up in the file, the scale to metres
  (fitted units), the method and its confidence;
* **components**: sets of faces connected through edges (a debris island, or a bit hanging
  on the surface by one vertex, is its own component), with their vertex and face counts.
* **mouth opening** / **mouth**: judged on the mesh put into the model frame by that pose, with
  the face module's finder (:func:`scantalk.geometry.face.features.mouth_opening_loop`): any
  boundary loop (also the only one, e.g. a closed bust's mouth slit) 2-11 cm wide, on the
  midline 1-7.5 cm below the nose and in front; else the lip contact line. Every loop is listed
  as a candidate with its position relative to the nose.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from scantalk.errors import MeshError
from scantalk.geometry import topology as T
from scantalk.geometry.align import estimate_alignment
from scantalk.geometry.face.cut import cut_mouth_open
from scantalk.geometry.face.features import locate_mouth, mouth_opening_loop, nose_tip
from scantalk.geometry.face.pose import rotation_angle_deg
from scantalk.geometry.face.units import guess_units
from scantalk.geometry.mesh import Mesh

__all__ = ["find_mouth_opening", "format_report", "guess_units", "inspect_mesh"]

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
        out.append({"edges": int(count[c]), "perimeter": float(per[c]), "vertex_ids": vids,
                    "centroid": pts.mean(axis=0).tolist(),
                    "extent": (pts.max(axis=0) - pts.min(axis=0)).tolist(),
                    "simple": bool(vids.size == count[c])})
    out.sort(key=lambda d: -d["perimeter"])
    return out


def _mouth(model: np.ndarray, faces: np.ndarray, loops: list[dict[str, Any]]) -> dict[str, Any]:
    """The mouth opening among ``loops`` (dicts of :func:`_loops`, longest first), judged in the model frame."""
    if not loops:
        return {"likely": False, "loop": None, "reason": "no boundary loops: closed surface, lips closed",
                "candidates": []}
    nose = nose_tip(model)
    found = mouth_opening_loop(model, faces, nose)
    candidates = []
    hit = None
    for i, loop in enumerate(loops):
        pts = model[loop["vertex_ids"]]
        rel = pts.mean(axis=0) - nose
        candidates.append({"loop": i, "edges": loop["edges"], "below_nose_m": round(float(-rel[1]), 4),
                           "off_midline_m": round(float(abs(rel[0])), 4),
                           "width_m": round(float(np.ptp(pts[:, 0])), 4)})
        if found is not None and hit is None and np.isin(found, loop["vertex_ids"]).all():
            hit = i
    if hit is None:
        return {"likely": False, "loop": None,
                "reason": "no boundary loop is mouth-sized (2-11 cm wide), on the midline, 1-7.5 cm below the nose "
                          "and in front: lips closed (or the pose was not found)", "candidates": candidates}
    single = " (the only boundary loop)" if len(loops) == 1 else ""
    return {"likely": True, "loop": hit, "edges": loops[hit]["edges"], "perimeter": loops[hit]["perimeter"],
            "reason": f"a mouth-sized boundary loop on the midline below the nose{single}", "candidates": candidates}


def find_mouth_opening(model_vertices: np.ndarray, faces: np.ndarray) -> dict[str, Any]:
    """Whether a mesh in the model frame has a mouth opening: ``{"likely", "loop", "reason", "candidates", ...}``."""
    v = np.asarray(model_vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    return _mouth(v, f, _loops(v, f))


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
        "units": guess_units(v[np.isfinite(v).all(axis=1)]).to_dict(),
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
        align = _pose(v, f, info, warnings) if finite else None
        model = align.alignment.to_model(v) if align is not None else v
        info["mouth_opening"] = _mouth(model, f, loops)
        info["mouth"] = _mouth_summary(model, f, align)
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
        cut = cut_mouth_open(model, f) if not info["mouth_opening"]["likely"] else None
        info["mouth_cut"] = cut.to_dict() if cut is not None else None
        if cut is not None:
            warnings.append(f"no mouth opening found: animate cuts it open {cut.describe()}")
        elif not info["mouth_opening"]["likely"]:
            warnings.append("no mouth opening found: the lips can move but not part")
    if mesh.is_point_cloud and finite and mesh.num_vertices >= 20:
        _pose(v, None, info, warnings)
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


def _pose(v: np.ndarray, f: np.ndarray | None, info: dict[str, Any], warnings: list[str]) -> Any:
    """Run the alignment the animation pipeline runs; put its pose, units and confidence in ``info``."""
    try:
        align = estimate_alignment(v, f, pose_cache=True)
    except MeshError as exc:
        info["pose"] = {"error": str(exc)}
        return None
    al = align.alignment
    forward = al.rotation.T @ np.array([0.0, 0.0, 1.0])
    up = al.rotation.T @ np.array([0.0, 1.0, 0.0])
    info["pose"] = {"method": align.method, "confidence": align.confidence, "confident": align.confident,
                    "units": align.units, "scale_to_metres": al.scale,
                    "rotation_deg": round(rotation_angle_deg(al.rotation, np.eye(3)), 2),
                    "face_looks_along": np.round(forward, 3).tolist(), "up_is": np.round(up, 3).tolist(),
                    "matrix": al.matrix().tolist(), "steps": align.steps}
    warnings.extend(align.warnings)
    return align


def _mouth_summary(model: np.ndarray, f: np.ndarray, align: Any) -> dict[str, Any] | None:
    try:
        mouth = locate_mouth(model, f)
    except MeshError as exc:
        return {"found": False, "reason": str(exc)}
    centre = align.alignment.to_user(mouth.lip_contact) if align is not None else mouth.lip_contact
    return {"found": True, "method": mouth.method, "has_opening": mouth.has_opening,
            "centre": np.round(centre, 6).tolist(), "half_width_m": round(mouth.half_width, 4)}


def _longest2(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return np.max(np.stack([((b - a) ** 2).sum(1), ((c - b) ** 2).sum(1), ((a - c) ** 2).sum(1)], 1), axis=1)


def _fmt(x: list[float]) -> str:
    return "(" + ", ".join(f"{float(c):.3g}" for c in x) + ")"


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
        m = info.get("mouth")
        if m:
            lines.append(f"  mouth: {'found by ' + m['method'] + ' at ' + _fmt(m['centre']) if m['found'] else m['reason']}")
        if info.get("mouth_cut"):
            mc = info["mouth_cut"]
            lines.append(f"  mouth cut for the model: {mc['width_mm']:.0f} mm along the lip contact line "
                         f"({mc['duplicated_vertices']} vertices split)")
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
    pose = info.get("pose")
    if pose and "error" not in pose:
        sure = "confident" if pose["confident"] else "UNSURE"
        lines.append(f"  pose: {pose['method']}, confidence {pose['confidence']:.2f} ({sure}); face looks along "
                     f"{_fmt(pose['face_looks_along'])}, up is {_fmt(pose['up_is'])} in the file "
                     f"(rotation {pose['rotation_deg']:.1f} deg); scale to metres {pose['scale_to_metres']:.4g} "
                     f"(units {pose['units']})")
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
