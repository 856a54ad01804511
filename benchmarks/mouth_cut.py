"""Does `scantalk animate` find the lips of a closed mouth and cut it open for the model?

    python benchmarks/mouth_cut.py [--json benchmarks/results/mouth_cut.json] [--update-readme]
        [--baseline OLD.json --baseline-label "git e2c5710"]   (this script run on an earlier checkout)
    python benchmarks/mouth_cut.py --from-json benchmarks/results/mouth_cut.json --update-readme

Every face the default model learnt from has a mouth slit; a face without one (a raw scan, a remesh,
a sculpted bust) is cut open along its lip contact line (``scantalk.geometry.face.cut``). Two sets:

* **zipped slits**: every mesh in ``../shared/data/meshes`` that has a mouth slit, and three procedural
  heads, put in the model frame as ``animate`` does (repair, pose fit), with the slit sealed by
  ``scantalk.data.synthetic.transfer.seal_mouth`` (no new vertices). The slit is the truth: the cut's
  width against the slit's, and how far the cut's path runs from the slit (registered faces roll their
  lips in, so their slit lies several mm behind the lips' front contact, where the cut goes);
* **closed as captured**: the meshes whose lips touch (the raw scan, MediaPipe's and MeshTalk's faces,
  the bust, the statue, procedural heads built without a slit); on the raw scan, the distance from the
  cut at the midline to its landmarks' lip contact (62/66).

A case counts as cut when ``cut_mouth_open`` returns a cut 30-70 mm wide.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import align  # the pose benchmark's mesh folder
from _common import add_report_args, shared_mesh_report

ROOT = Path(__file__).resolve().parents[1]
README_MARKER = "mouth-cut"  # <!-- mouth-cut:start --> ... <!-- mouth-cut:end --> in the README
WIDTH_MM = (30.0, 70.0)


def _slit_meshes() -> list[str]:
    m = align.MESHES

    def rel(pattern: str) -> list[str]:
        return sorted(str(Path(p).relative_to(m)) for p in glob.glob(str(m / pattern)))

    return (["flame/FLAME_sample.ply", "flame/FLAME_sample_remeshed.ply"] + rel("vocaset_templates/*.ply")
            + rel("biwi6_templates/*.obj") + rel("multiface_templates/*.ply")
            + ["other_topologies/sfm_3448_mean.obj", "other_topologies/sfm_reference_845.obj", "other_topologies/thanos.ply",
               "arkit/blendshapes/Neutral.obj"] + rel("other_topologies/spacetime_face_*.ply"))


CLOSED = ["scans/head_scan_47k.obj", "other_topologies/mediapipe_canonical_face.obj",
          "other_topologies/meshtalk_face_template.obj", "scans/max_planck_bust_10k.obj", "scans/igea_statue_134k.ply"]


def _model_frame(rel: str):
    """(mesh in the model frame, the alignment) as ``animate`` prepares it; procedural heads as built."""
    from scantalk.data.synthetic.head import procedural_head
    from scantalk.geometry.align import estimate_alignment
    from scantalk.geometry.io import read_mesh
    from scantalk.geometry.mesh import Mesh
    from scantalk.geometry.repair import repair_mesh

    if rel.startswith("procedural:"):
        seed, slit = rel.split(":")[1:]
        return procedural_head(seed=int(seed), resolution=5000, mouth_opening=slit == "slit"), None
    work = repair_mesh(read_mesh(align.MESHES / rel)).mesh
    al = estimate_alignment(work.vertices, work.faces)
    return Mesh(al.alignment.to_model(work.vertices), work.faces), al.alignment


def _cut_row(v: np.ndarray, f: np.ndarray) -> tuple[dict[str, Any], Any]:
    """The cut's row and the cut (or None)."""
    from scantalk.geometry.face.cut import cut_mouth_open

    t0 = time.perf_counter()
    cut = cut_mouth_open(v, f)
    row: dict[str, Any] = {"seconds": time.perf_counter() - t0, "cut": cut is not None, "width_mm": None}
    if cut is not None:
        row.update(width_mm=cut.width_mm, path_rise_mm=1000 * float(np.ptp(v[cut.path, 1])),
                   duplicated_vertices=int(cut.source.size))
    row["ok"] = bool(cut is not None and WIDTH_MM[0] <= row["width_mm"] <= WIDTH_MM[1])
    return row, cut


def measure() -> dict[str, Any]:
    from scantalk.data.synthetic.transfer import seal_mouth
    from scantalk.geometry.face.features import mouth_opening_loop

    zipped = []
    for rel in _slit_meshes() + [f"procedural:{s}:slit" for s in (1, 2, 3)]:
        mesh, _ = _model_frame(rel)
        v = mesh.vertices
        loop = mouth_opening_loop(v, mesh.faces)
        if loop is None:
            zipped.append({"mesh": rel, "slit_found": False, "ok": False, "cut": False})
            continue
        sealed = seal_mouth(mesh, loop)
        row, cut = _cut_row(v, sealed.faces)
        row.update(mesh=rel, slit_found=True, slit_width_mm=1000 * float(np.ptp(v[loop, 0])))
        if cut is not None:
            d = np.linalg.norm(v[cut.path][:, None] - v[loop][None], axis=2).min(axis=1)
            row["path_to_slit_mm"] = 1000 * float(np.median(d))
        zipped.append(row)
        print(f"zipped {rel}: {row}", flush=True)
    closed = []
    for rel in CLOSED + [f"procedural:{s}:closed" for s in (1, 2, 3)]:
        mesh, alignment = _model_frame(rel)
        row, cut = _cut_row(mesh.vertices, mesh.faces)
        row["mesh"] = rel
        if cut is not None and rel == "scans/head_scan_47k.obj":
            lm = np.load(align.MESHES / "scans/head_scan_47k_landmarks51.npy")  # 51-point convention: 62 -> 45
            contact = alignment.to_model(0.5 * (lm[62 - 17] + lm[66 - 17])[None])[0]
            p = mesh.vertices[cut.path]
            row["landmark_error_mm"] = 1000 * float(np.linalg.norm(p[np.argmin(np.abs(p[:, 0] - contact[0]))] - contact))
        closed.append(row)
        print(f"closed {rel}: {row}", flush=True)
    return {"zipped_slits": zipped, "closed": closed, "width_bounds_mm": list(WIDTH_MM), "loadavg": os.getloadavg()[0]}


def _rows(doc: dict[str, Any], code: str) -> list[str]:
    z, c = doc["zipped_slits"], doc["closed"]
    cut = [r for r in z if r["ok"]]
    ratio = [r["width_mm"] / r["slit_width_mm"] for r in cut]
    width = f"{np.median(ratio):.2f} ({min(ratio):.2f}-{max(ratio):.2f})" if cut else "-"
    to_slit = f"{np.median([r['path_to_slit_mm'] for r in cut]):.1f}" if cut else "-"
    return [(f"| zipped slits | {code} | {len(z)} | {sum(r['ok'] for r in z)} | {width} | {to_slit} | "
             f"{np.median([r['seconds'] for r in z if 'seconds' in r]):.2f} |"),
            f"| closed as captured | {code} | {len(c)} | {sum(r['ok'] for r in c)} | - | - | {np.median([r['seconds'] for r in c]):.2f} |"]


def table(doc: dict[str, Any]) -> str:
    z, c = doc["zipped_slits"], doc["closed"]
    lines = [("| set | code | meshes | cut open | cut width / slit width, median (range) | cut path to the slit, median mm "
              "| s per face, median |"),
             "|---|---|---:|---:|---:|---:|---:|", *_rows(doc, "this version")]
    if "baseline" in doc:  # the same script run on an earlier version of the code
        lines += _rows(doc["baseline"], doc["baseline"]["label"])
    closed = [f"{Path(r['mesh']).stem} " + (f"{r['width_mm']:.0f} mm" if r["cut"] else "not cut")
              + (f" ({r['landmark_error_mm']:.1f} mm from the landmarks' lip contact)" if "landmark_error_mm" in r else "")
              for r in c]
    lines += ["", "Closed as captured: " + ", ".join(closed) + "."]
    missed = [Path(r["mesh"]).stem for r in z if not r["ok"]]
    if missed:
        lines.append("Zipped slits not cut: " + ", ".join(missed) + ".")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_report_args(ap, ROOT / "benchmarks" / "results" / "mouth_cut.json")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="the JSON of this script run on an earlier version of the code, shown beside this run")
    ap.add_argument("--baseline-label", default="earlier version", help="what --baseline measured (e.g. a git commit)")
    args = ap.parse_args()

    def run() -> dict[str, Any]:
        doc = measure()
        if args.baseline:
            base = json.loads(args.baseline.read_text())
            doc["baseline"] = {"label": args.baseline_label, "zipped_slits": base["zipped_slits"], "closed": base["closed"]}
        return doc

    note = ("_Measured by `python benchmarks/mouth_cut.py` into `benchmarks/results/mouth_cut.json`; this table "
            "is printed from that file by `--from-json benchmarks/results/mouth_cut.json --update-readme`._")
    return shared_mesh_report(args, measure=run, render=table, marker=README_MARKER, note=note, needs=align.MESHES)


if __name__ == "__main__":
    raise SystemExit(main())
