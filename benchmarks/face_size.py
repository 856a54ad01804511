"""How much real faces differ in size: the limit of sizing a face of unknown units from geometry alone.

    python benchmarks/face_size.py [--json benchmarks/results/face_size.json] [--update-readme]
    python benchmarks/face_size.py --from-json benchmarks/results/face_size.json --update-readme

A mesh in arbitrary units (the pose benchmark's factor 10^U(-1, 1) cases) can only be sized by
assuming a typical face. This measures, on every mesh of the pose benchmark whose units are known
(``benchmarks/align.py``'s list), three size cues in millimetres after the pose fit: the fitted scale
against the reference face (``scantalk.geometry.face.pose.estimate_pose``), the nose tip to the lip
contact (vertical), and the mouth width (corner to corner, where a mouth opening is found). For each
cue it reports the spread over the meshes and the share of meshes within 10 % of the cue's median:
an estimator that sizes every face like the typical face reaches at most that share on arbitrary
scales, whatever it measures with that cue.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import align  # the pose benchmark's mesh list and loader
from _common import add_report_args, shared_mesh_report

ROOT = Path(__file__).resolve().parents[1]
TOL = 0.10
README_MARKER = "face-size"  # <!-- face-size:start --> ... <!-- face-size:end --> in the README
ALIGN_JSON = ROOT / "benchmarks" / "results" / "align.json"


def measure() -> dict:
    """Per-mesh cues (mm, or the fitted scale) and per-cue spread."""
    from scantalk.errors import MeshError
    from scantalk.geometry.face.features import locate_mouth, nose_tip
    from scantalk.geometry.face.pose import estimate_pose

    rows = []
    for case in align.mesh_list(False):
        if case["s0"] is None or case["frame"] != "identity":  # units unknown, or the frame is not known
            continue
        mesh = align.load(case)
        v, f = mesh.vertices * case["s0"], mesh.faces  # metres, the model frame
        fit = estimate_pose(v, f)
        x = fit.scale * v @ fit.rotation.T + fit.translation
        row = {"name": case["name"], "family": case["family"], "fit_scale": float(fit.scale),
               "nose_to_lips_mm": None, "mouth_width_mm": None, "mouth_method": None}
        try:
            mouth = locate_mouth(x, f)
            row["nose_to_lips_mm"] = float(1000 * (nose_tip(x)[1] - mouth.lip_contact[1]) / fit.scale)
            row["mouth_method"] = mouth.method
            if mouth.method == "opening":
                row["mouth_width_mm"] = float(2000 * mouth.half_width / fit.scale)
        except MeshError as exc:
            row["mouth_method"] = f"not found: {exc}"
        rows.append(row)
    cues = {}
    for key in ("fit_scale", "nose_to_lips_mm", "mouth_width_mm"):
        vals = np.array([r[key] for r in rows if r[key] is not None], dtype=np.float64)
        med = float(np.median(vals))
        rel = vals / med - 1.0
        cues[key] = {"meshes": int(vals.size), "median": med, "min": float(vals.min()), "max": float(vals.max()),
                     "cv": float(vals.std() / vals.mean()), "within_10pct_of_median": float(np.mean(np.abs(rel) <= TOL))}
    # the fitted scale against the truth (1: metres): what the pipeline does on arbitrary scales
    fs = np.array([r["fit_scale"] for r in rows])
    cues["fit_scale"]["within_10pct_of_truth"] = float(np.mean(np.abs(fs - 1.0) <= TOL))
    return {"meshes": rows, "cues": cues, "tolerance": TOL, "loadavg": os.getloadavg()[0]}


def table(doc: dict) -> str:
    lines = ["| cue | meshes | median | range | spread (CV) | within 10 % of the median |", "|---|---|---|---|---|---|"]
    for key, c in doc["cues"].items():
        lines.append(f"| {key} | {c['meshes']} | {c['median']:.3g} | {c['min']:.3g} - {c['max']:.3g} | "
                     f"{100 * c['cv']:.1f} % | {100 * c['within_10pct_of_median']:.0f} % |")
    fit = doc["cues"]["fit_scale"]
    best = max(c["within_10pct_of_median"] for c in doc["cues"].values())
    lines += ["", f"The fitted scale is within 10 % of the true one on {100 * fit['within_10pct_of_truth']:.0f} % of the "
              f"meshes; the best single cue is within 10 % of the typical face on {100 * best:.0f} %."]
    if ALIGN_JSON.is_file():  # what that means for the pose benchmark's arbitrary-scale cases
        cases = [c for m in json.loads(ALIGN_JSON.read_text())["meshes"] for c in m["cases"]]
        share = sum(c["kind"] == "x" for c in cases) / len(cases)
        cap = (1 - share) + share * best
        lines[-1] += (f" Arbitrary scales are {100 * share:.0f} % of the pose benchmark's cases, so sizing faces like "
                      f"the typical face by any one of these cues caps its within-bounds share near {100 * cap:.0f} % even with every rotation "
                      f"and unit right (target 95 %).")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_report_args(ap, ROOT / "benchmarks" / "results" / "face_size.json")
    args = ap.parse_args()
    note = ("_How much the faces of the pose benchmark differ in size, measured by `python benchmarks/face_size.py` "
            "into `benchmarks/results/face_size.json`: the limit of sizing a face of unknown units from its "
            "geometry._")
    return shared_mesh_report(args, measure=measure, render=table, marker=README_MARKER, note=note, needs=align.MESHES)


if __name__ == "__main__":
    raise SystemExit(main())
