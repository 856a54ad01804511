"""How much of the pose benchmark's rotation error is the face's identity, not the fit (#14).

    python benchmarks/pose_identity.py [--json benchmarks/results/pose_identity.json] [--update-readme]
    python benchmarks/pose_identity.py --from-json benchmarks/results/pose_identity.json --update-readme

Every registered face of ``../shared`` in the VOCA frame (FLAME_sample, the 12 VOCAset, 14 BIWI_6
and 11 Multiface subjects: their file frame is the benchmark's rotation truth) is fitted as stored,
upright, so the error is the fit's bias alone (under random rotations the fit lands within about a degree
of it on most poses, with an occasional other minimum). Per mesh, the rotation error and its x / y / z Euler parts in
degrees (x = pitch, the nod) of:

* ``fit``: :func:`scantalk.geometry.face.pose.estimate_pose` as shipped (our procedural reference);
* ``fit_flame_reference``: the same fit with FLAME_sample's central face as the reference (its core
  region sampled like ours): is the reference's shape the cause?
* on the FLAME topology only (true correspondences, no fit at all): the rigid Procrustes rotation to
  FLAME_sample of the 68 iBUG landmarks (``landmarks68``), of the 51 inner ones (``landmarks51``)
  and of all vertices (``all_vertices``): the spread a landmark- or correspondence-based pose has
  from identity alone.

Writes the per-mesh rows and per-family pitch statistics (mean, standard deviation, range).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))
import align  # the pose benchmark's mesh list and loader
from _common import add_report_args, shared_mesh_report

ROOT = Path(__file__).resolve().parents[1]
README_MARKER = "pose-identity"  # <!-- pose-identity:start --> ... <!-- pose-identity:end --> in the README

LANDMARKS = align.SHARED / "data" / "masks" / "flame" / "landmarks68.txt"


def _angles(r: np.ndarray) -> dict[str, float]:
    rot = Rotation.from_matrix(r)
    e = rot.as_euler("xyz", degrees=True)
    return {"total": round(float(np.degrees(rot.magnitude())), 2), "pitch": round(float(e[0]), 2),
            "yaw": round(float(e[1]), 2), "roll": round(float(e[2]), 2)}


def _rigid(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation that best maps the centred points ``a`` onto ``b`` (rows are corresponding points),
    as ``benchmarks/align.py``'s file-frame check fits it."""
    rot, _ = Rotation.align_vectors(b - b.mean(axis=0), a - a.mean(axis=0))
    return rot.as_matrix()


def _flame_core(flame_v: np.ndarray, flame_f: np.ndarray):
    """FLAME_sample's central face sampled like our reference's core (|x| < 6 cm, chin to forehead,
    front-facing), nose tip moved onto our reference's."""
    from scantalk.geometry.face.reference import core_triangles, reference_face
    from scantalk.geometry.face.surface import sample_surface

    ref = reference_face()
    v = flame_v - flame_v[np.argmax(flame_v[:, 2])] + ref.nose_tip
    pts, nrm = sample_surface(v, flame_f[core_triangles(v, flame_f)], len(ref.core_points), seed=0)
    return replace(ref, core_points=pts, core_normals=nrm)


def measure() -> dict:
    import scantalk.geometry.face.pose as pose_mod

    cases = [c for c in align.mesh_list(True) if c["family"] == "registered"]
    meshes = {c["name"]: align.load(c) for c in cases}
    flame = meshes["FLAME_sample"]
    lm = np.loadtxt(LANDMARKS).astype(np.int64)
    rows = []
    for c in cases:
        m = meshes[c["name"]]
        row = {"name": c["name"], "family": _family(c["name"]),
               "fit": _angles(pose_mod.estimate_pose(m.vertices, m.faces).rotation)}
        if m.num_vertices == flame.num_vertices:
            row["landmarks68"] = _angles(_rigid(m.vertices[lm], flame.vertices[lm]))
            row["landmarks51"] = _angles(_rigid(m.vertices[lm[17:]], flame.vertices[lm[17:]]))
            row["all_vertices"] = _angles(_rigid(m.vertices, flame.vertices))
        rows.append(row)
    # the same fit against FLAME_sample's face: swap the reference the fit reads, then restore it
    saved = pose_mod.reference_face
    swapped = _flame_core(flame.vertices, flame.faces)
    try:
        pose_mod.reference_face = lambda: swapped
        pose_mod._reference_tree.cache_clear()
        for row, c in zip(rows, cases):
            m = meshes[c["name"]]
            row["fit_flame_reference"] = _angles(pose_mod.estimate_pose(m.vertices, m.faces).rotation)
    finally:
        pose_mod.reference_face = saved
        pose_mod._reference_tree.cache_clear()
    return {"note": " ".join(__doc__.split("\n\n")[2].split()), "rows": rows, "families": _summary(rows)}


def _family(name: str) -> str:
    return ("VOCAset" if name.startswith("FaceTalk") else "BIWI_6" if name.startswith("BIWI6")
            else "Multiface" if name.startswith("multiface") else "FLAME_sample")


def _summary(rows: list[dict]) -> list[dict]:
    out = []
    for fam in ("VOCAset", "BIWI_6", "Multiface"):
        sub = [r for r in rows if r["family"] == fam]
        for method in ("fit", "fit_flame_reference", "landmarks68", "landmarks51", "all_vertices"):
            vals = [r[method] for r in sub if method in r]
            if not vals:
                continue
            p = np.array([v["pitch"] for v in vals])
            t = np.array([v["total"] for v in vals])
            out.append({"family": fam, "method": method, "meshes": len(vals),
                        "pitch_mean": round(float(p.mean()), 2), "pitch_std": round(float(p.std()), 2),
                        "pitch_min": round(float(p.min()), 2), "pitch_max": round(float(p.max()), 2),
                        "total_median": round(float(np.median(t)), 2), "total_max": round(float(t.max()), 2),
                        "over_10_deg": int((t > 10.0).sum())})
    return out


_LABEL = {"fit": "pose fit (ours)", "fit_flame_reference": "pose fit, FLAME_sample as reference",
          "landmarks68": "68 true landmarks, Procrustes", "landmarks51": "51 inner true landmarks, Procrustes",
          "all_vertices": "all vertices, Procrustes"}


def table(data: dict) -> str:
    """The README block: per family and method, the pitch statistics and the error, and a reading."""
    lines = ["| family | method | meshes | pitch mean | pitch std | pitch range | error median / max | over 10 deg |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for s in data["families"]:
        lines.append(f"| {s['family']} | {_LABEL[s['method']]} | {s['meshes']} | {s['pitch_mean']:.1f} | "
                     f"{s['pitch_std']:.1f} | {s['pitch_min']:.1f} .. {s['pitch_max']:.1f} | "
                     f"{s['total_median']:.1f} / {s['total_max']:.1f} | {s['over_10_deg']} |")
    by = {(s["family"], s["method"]): s for s in data["families"]}
    fit, ref, lm = by[("VOCAset", "fit")], by[("VOCAset", "fit_flame_reference")], by[("VOCAset", "landmarks68")]
    bf, br = by[("BIWI_6", "fit")], by[("BIWI_6", "fit_flame_reference")]
    mf, mr = by[("Multiface", "fit")], by[("Multiface", "fit_flame_reference")]
    verdict = ("a face's pitch is defined by its shape only to a few degrees, and a better reference face narrows "
               "that spread without removing it" if ref["pitch_std"] > 0.5 * fit["pitch_std"]
               else "most of the spread is the reference face's shape")
    lines += ["", f"Reading: on VOCAset, whose file frames agree to a pitch std of "
              f"{by[('VOCAset', 'all_vertices')]['pitch_std']:.1f} deg (all vertices), our fit's pitch has a std of "
              f"{fit['pitch_std']:.1f} deg over the faces, {ref['pitch_std']:.1f} deg with FLAME_sample's own face as the "
              f"reference and {lm['pitch_std']:.1f} deg from the 68 true landmarks. The mean pitch of BIWI_6 is "
              f"{bf['pitch_mean']:.1f} deg with our reference and {br['pitch_mean']:.1f} deg with FLAME_sample's; of "
              f"Multiface {mf['pitch_mean']:.1f} and {mr['pitch_mean']:.1f} deg. So {verdict}."]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_report_args(ap, ROOT / "benchmarks" / "results" / "pose_identity.json")
    args = ap.parse_args()
    note = ("_How much of the pose fit's rotation error is the face's identity: the registered faces fitted "
            "upright, measured by `python benchmarks/pose_identity.py` into `benchmarks/results/pose_identity.json` "
            "(degrees; pitch = the x Euler angle, the nod)._")
    return shared_mesh_report(args, measure=measure, render=table, marker=README_MARKER, note=note, needs=align.MESHES)


if __name__ == "__main__":
    raise SystemExit(main())
