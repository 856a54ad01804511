"""Pose benchmark: rotation, scale, failure and confident-but-wrong rates of the alignment.

    python benchmarks/align.py [--json align.json] [--rotations 50] [--seed 0] [--full] [--jobs 2] [--update-readme]
    python benchmarks/align.py --seed 1 --rotations 24 --cases-only --json benchmarks/results/align_calibration_run.json
    python benchmarks/align_calibrate.py benchmarks/results/align_calibration_run.json --json benchmarks/results/align_calibration.json
    python benchmarks/align.py --cases-only --json a.json && python benchmarks/align.py --checks-into a.json --json a.json

Every mesh in ``../shared/data/meshes`` (registered faces, other topologies, the raw scan, the
statue, the bust; ``--full`` every VOCAset / BIWI_6 / Multiface subject, else 3 of each), crops
(the face cut out of a Multiface head with a ragged border; the raw scan with its right side cut
off and 8 holes) and project-generated meshes (a procedural head, the single-loop slit bust), each
under ``--rotations`` random rotations uniform on SO(3) (``Rotation.random``), a scale cycling
through metres / centimetres / millimetres / an arbitrary factor 10^U(-1, 1) on metres, and a
random translation (about 0.3 m). Each case runs ``scantalk.geometry.align.estimate_alignment``
with no hints, exactly what ``scantalk animate`` does.

Truth: ``model = s0 * R0 @ file`` is each file's known frame (VOCA-frame meshes: identity in
metres; MediaPipe cm, MeshTalk / SFM mm, +z front; Spacetime faces: camera space in mm, rotated
in-plane and pitched about 17 degrees, so R0 is the fit of the file as stored: ``rotation ref =
self``, a consistency measure). Where the file's
units are arbitrary (BIWI full, the statue, the bust) ``s0`` is the fitted scale of the file as
stored (``scale ref = self``: scale error then measures consistency, not absolute size) and only
arbitrary factors are applied. A case succeeds with rotation error <= 10 degrees and scale error
<= 10 %; it is confident-but-wrong when it fails with the confidence at or above the threshold.

Also: how well the registered families' file frames (the rotation truth of their meshes) agree,
each subject rigidly fitted to its family's mean shape without the pose fit; the mouth (found on
the aligned file mesh; distance to the 62/66 landmark midpoint where landmarks exist); and the
alignment time of the 47k-vertex raw scan (target <= 2 s on 2 cores), with the load average
beside every time.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import platform
import sys
import time
from collections import Counter
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SCANTALK_SHARED", ROOT.parent / "shared"))
MESHES = SHARED / "data" / "meshes"
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
ROT_TOL_DEG, SCALE_TOL = 10.0, 0.10
#: the run the pose fit's confidence ramps were calibrated on (scantalk.geometry.face.pose)
CALIBRATED_ON = "seed 1, 10 rotations per mesh, before the mirror-plane refinement (not re-calibrated since)"
README_BEGIN, README_END = "<!-- pose-benchmark:begin -->", "<!-- pose-benchmark:end -->"


def mesh_list(full: bool) -> list[dict[str, Any]]:
    """(name, family, path or generator, s0 or None (self), R0 kind)."""
    pick = (lambda xs: xs) if full else (lambda xs: xs[:3])
    out: list[dict[str, Any]] = []

    def add(name: str, family: str, path: str, s0: float | None, frame: str = "identity", crop: str | None = None):
        out.append({"name": name, "family": family, "path": path, "s0": s0, "frame": frame, "crop": crop})

    add("FLAME_sample", "registered", "flame/FLAME_sample.ply", 1.0)
    for p in pick(sorted(glob.glob(str(MESHES / "vocaset_templates/*.ply")))):
        add(Path(p).stem, "registered", p, 1.0)
    for p in pick(sorted(glob.glob(str(MESHES / "biwi6_templates/*.obj")))):
        add("BIWI6_" + Path(p).stem, "registered", p, 1.0)
    for p in pick(sorted(glob.glob(str(MESHES / "multiface_templates/*.ply")))):
        add("multiface_" + Path(p).stem, "registered", p, 1.0)
    add("FLAME_remeshed", "other topology", "flame/FLAME_sample_remeshed.ply", 1.0)
    add("thanos", "other topology", "other_topologies/thanos.ply", 1.0)
    add("mediapipe", "other topology", "other_topologies/mediapipe_canonical_face.obj", 0.01)
    add("meshtalk", "other topology", "other_topologies/meshtalk_face_template.obj", 0.001)
    add("sfm_3448", "other topology", "other_topologies/sfm_3448_mean.obj", 0.001)
    add("sfm_845", "other topology", "other_topologies/sfm_reference_845.obj", 0.001)
    for e in ("neutral", "smile", "surprise", "disgust"):
        add(f"spacetime_{e}", "other topology", f"other_topologies/spacetime_face_{e}.ply", 0.001, "fitted")
    add("arkit_neutral", "other topology", "arkit/blendshapes/Neutral.obj", 1.0)
    add("BIWI_full", "other topology", "biwi_full/BIWI.ply", None)
    add("head_scan_47k", "raw scan", "scans/head_scan_47k.obj", 1.0)
    add("igea_statue", "statue / bust", "scans/igea_statue_134k.ply", None)
    add("max_planck_bust", "statue / bust", "scans/max_planck_bust_10k.obj", None)
    add("multiface_face_crop", "crop", "multiface_templates/20171024.ply", 1.0, crop="face")
    add("head_scan_partial", "crop", "scans/head_scan_47k.obj", 1.0, crop="partial")
    add("procedural_head", "generated", "procedural:head", 1.0)
    add("slit_bust", "generated", "procedural:bust", 1.0)
    return out


def load(case: dict[str, Any]):
    from scantalk.data.synthetic.head import procedural_head, sculpted_bust
    from scantalk.geometry.io import read_mesh
    from scantalk.geometry.mesh import Mesh
    from scantalk.geometry.repair import repair_mesh

    if case["path"] == "procedural:head":
        mesh = procedural_head(seed=7, resolution=5000, triangulation="random")
    elif case["path"] == "procedural:bust":
        mesh = sculpted_bust(seed=3, resolution=5000)
    else:
        mesh = read_mesh(MESHES / case["path"] if not os.path.isabs(case["path"]) else case["path"])
        mesh = repair_mesh(mesh).mesh  # what the pipeline aligns
    if case["crop"]:
        v, f = mesh.vertices, mesh.faces
        rng = np.random.default_rng(5)
        c = v[f].mean(axis=1)
        if case["crop"] == "face":  # the face cut out of a head, ragged border
            ragged = 0.01 * np.sin(40 * c[:, 0]) * np.cos(30 * c[:, 1]) + 0.004 * rng.standard_normal(len(f))
            keep = (c[:, 2] > 0.0 + ragged) & (c[:, 1] > -0.12 + ragged) & (c[:, 1] < 0.11)
        else:  # a partial scan: the right side cut off, 8 holes
            keep = c[:, 0] < 0.045
            for centre in v[rng.choice(len(v), 8, replace=False)]:
                keep &= np.linalg.norm(c - centre, axis=1) > 0.012
        used = np.unique(f[keep])
        remap = -np.ones(len(v), dtype=np.int64)
        remap[used] = np.arange(len(used))
        mesh = Mesh(v[used], remap[f[keep]])
    return mesh


def run_mesh(args: tuple[dict[str, Any], int, int]) -> dict[str, Any]:
    from scipy.spatial.transform import Rotation

    from scantalk.geometry.align import estimate_alignment
    from scantalk.geometry.face import CONFIDENCE_THRESHOLD
    from scantalk.geometry.face.pose import estimate_pose, rotation_angle_deg

    case, rotations, seed = args
    mesh = load(case)
    v, f = mesh.vertices, mesh.faces
    s0, r0 = case["s0"], np.eye(3)
    if case["frame"] == "fitted" or s0 is None:
        fit = estimate_pose(v, f)
        if case["frame"] == "fitted":
            r0 = fit.rotation
        if s0 is None:
            s0 = fit.scale
    rng = np.random.default_rng([seed, len(case["name"])])
    kinds = ["m", "cm", "mm", "x"] if case["s0"] is not None else ["x"]
    rows = []
    for i in range(rotations):
        rot = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
        kind = kinds[i % len(kinds)]
        metres_to_user = 1.0 / UNITS[kind] if kind != "x" else float(10 ** rng.uniform(-1, 1))
        c = s0 * metres_to_user  # file units -> user units
        t = rng.normal(size=3) * 0.3 * metres_to_user
        user = c * v @ rot.T + t
        s_true, r_true = s0 / c, r0 @ rot.T
        t0 = time.perf_counter()
        res = estimate_alignment(user, f)
        sec = time.perf_counter() - t0
        al = res.alignment
        rot_err = rotation_angle_deg(al.rotation, r_true)
        scale_err = abs(al.scale / s_true - 1.0)
        ok = rot_err <= ROT_TOL_DEG and scale_err <= SCALE_TOL
        pose = res.pose or {}
        rows.append({"kind": kind, "rot_err_deg": rot_err, "scale_err": scale_err, "ok": ok,
                     "confident": bool(res.confident), "confidence": float(res.confidence),
                     "method": res.method, "seconds": sec,
                     "fit_rot_err_deg": rotation_angle_deg(np.asarray(pose["rotation"]), r_true) if pose else None,
                     "fit_scale_err": abs(pose["scale"] / s_true - 1.0) if pose else None,
                     "inliers": pose.get("inliers"), "margin_mm": 1000 * pose["margin"] if pose else None,
                     "nose_prominence_mm": pose.get("nose_prominence_mm"),
                     # the fit as a trusted fit would be used: its units' scale error and whether they are
                     # sure (what `confident` needs besides the fit's confidence), for the calibration
                     **_if_trusted(pose, user, s_true)})
    return {"name": case["name"], "family": case["family"], "vertices": int(mesh.num_vertices),
            "scale_ref": "known units" if case["s0"] is not None else "self",
            "rotation_ref": "self" if case["frame"] == "fitted" else "known frame", "cases": rows,
            "threshold": CONFIDENCE_THRESHOLD, "loadavg": os.getloadavg()[0]}


def _if_trusted(pose: dict[str, Any], user: np.ndarray, s_true: float) -> dict[str, Any]:
    from scantalk.geometry.align import _fitted_units
    from scantalk.geometry.face import guess_units

    if not pose:
        return {"units_sure": None, "trusted_scale_err": None}
    _, scale, sure = _fitted_units(float(pose["scale"]), guess_units(user))
    return {"units_sure": bool(sure), "trusted_scale_err": abs(scale / s_true - 1.0)}


def mouth_checks() -> list[dict[str, Any]]:
    """The mouth on every registered face / other topology (and the slit bust), in the aligned frame."""
    from scantalk.data.synthetic.head import sculpted_bust
    from scantalk.geometry.align import estimate_alignment
    from scantalk.geometry.face.features import locate_mouth
    from scantalk.geometry.io import read_mesh
    from scantalk.geometry.repair import repair_mesh
    from scantalk.errors import MeshError

    lm_flame = np.loadtxt(SHARED / "data/masks/flame/landmarks68.txt").astype(int)
    lm_arkit = np.loadtxt(MESHES / "arkit/landmarks68.txt").astype(int)
    lm_scan = np.load(MESHES / "scans/head_scan_47k_landmarks51.npy")
    paths = (["flame/FLAME_sample.ply", "flame/FLAME_sample_remeshed.ply"]
             + sorted(str(Path(p).relative_to(MESHES)) for p in glob.glob(str(MESHES / "vocaset_templates/*.ply")))
             + sorted(str(Path(p).relative_to(MESHES)) for p in glob.glob(str(MESHES / "biwi6_templates/*.obj")))
             + sorted(str(Path(p).relative_to(MESHES)) for p in glob.glob(str(MESHES / "multiface_templates/*.ply")))
             + sorted(str(Path(p).relative_to(MESHES)) for p in glob.glob(str(MESHES / "other_topologies/*.*")))
             + ["arkit/blendshapes/Neutral.obj", "biwi_full/BIWI.ply", "scans/head_scan_47k.obj"])
    out = []
    for rel in paths + ["procedural:bust"]:
        if rel == "procedural:bust":
            mesh = sculpted_bust(seed=3, resolution=5000)
            work = mesh
        else:
            mesh = read_mesh(MESHES / rel)
            work = repair_mesh(mesh).mesh
        al = estimate_alignment(work.vertices, work.faces)
        model = al.alignment.to_model(work.vertices)
        row: dict[str, Any] = {"mesh": rel, "confident": al.confident}
        try:
            m = locate_mouth(model, work.faces)
            row.update(found=True, method=m.method)
        except MeshError:
            row.update(found=False, method=None)
            out.append(row)
            continue
        truth = None
        if rel.startswith("flame/FLAME_sample.ply") or rel.startswith("vocaset_templates"):
            truth = 0.5 * (mesh.vertices[lm_flame[62]] + mesh.vertices[lm_flame[66]])
        elif rel.startswith("arkit"):
            truth = 0.5 * (mesh.vertices[lm_arkit[62]] + mesh.vertices[lm_arkit[66]])
        elif rel == "scans/head_scan_47k.obj":
            truth = 0.5 * (lm_scan[62 - 17] + lm_scan[66 - 17])
        if truth is not None:  # distance in metres of the model frame (these files are in metres)
            row["landmark_error_mm"] = float(np.linalg.norm(al.alignment.to_model(truth) - m.lip_contact) * 1000)
        out.append(row)
    return out


FRAME_FAMILIES = (("VOCAset", "vocaset_templates/*.ply"), ("BIWI_6", "biwi6_templates/*.obj"),
                  ("Multiface", "multiface_templates/*.ply"))


def frame_checks() -> list[dict[str, Any]]:
    """How well the file frames of each registered family agree, independently of the pose fit: every
    subject's rotation onto its family's mean shape (same topology: rigid fit on all vertices), in
    degrees. The benchmark's rotation truth for these meshes is their file frame."""
    from scipy.spatial.transform import Rotation

    from scantalk.geometry.io import read_mesh

    out = []
    for family, pattern in FRAME_FAMILIES:
        paths = sorted(glob.glob(str(MESHES / pattern)))
        verts = np.stack([read_mesh(p).vertices for p in paths])
        mean = verts.mean(axis=0)
        mean = mean - mean.mean(axis=0)
        angles = {}
        for p, v in zip(paths, verts, strict=True):
            rot, _ = Rotation.align_vectors(mean, v - v.mean(axis=0))
            angles[Path(p).stem] = float(np.degrees(rot.magnitude()))
        a = np.array(list(angles.values()))
        out.append({"family": family, "subjects": len(paths), "median_deg": float(np.median(a)),
                    "max_deg": float(a.max()), "per_subject_deg": angles})
    return out


def timing() -> dict[str, Any]:
    from scantalk.geometry.align import estimate_alignment
    from scantalk.geometry.io import read_mesh
    from scantalk.geometry.repair import repair_mesh

    mesh = repair_mesh(read_mesh(MESHES / "scans/head_scan_47k.obj")).mesh
    times, cpu = [], []
    for _ in range(3):
        t0, c0 = time.perf_counter(), time.process_time()
        estimate_alignment(mesh.vertices, mesh.faces)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"mesh": "head_scan_47k", "vertices": mesh.num_vertices, "best_s": min(times), "cpu_s": min(cpu),
            "loadavg": os.getloadavg()[0]}


def summarise(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    order = ["registered", "other topology", "raw scan", "statue / bust", "crop", "generated"]
    rows = []
    for fam in order + ["all"]:
        cases = [c for r in results if fam in ("all", r["family"]) for c in r["cases"]]
        if not cases:
            continue
        rot = np.array([c["rot_err_deg"] for c in cases])
        sc = np.array([c["scale_err"] for c in cases])
        ok = np.array([c["ok"] for c in cases])
        conf = np.array([c["confident"] for c in cases])
        rows.append({"family": fam, "meshes": sum(1 for r in results if fam in ("all", r["family"])),
                     "cases": len(cases), "rot_median": float(np.median(rot)), "rot_p95": float(np.quantile(rot, 0.95)),
                     "scale_median": float(np.median(sc)), "ok_rate": float(ok.mean()),
                     "failure_rate": float(1 - ok.mean()), "unsure_rate": float(1 - conf.mean()),
                     "confident_wrong_rate": float((conf & ~ok).mean()),
                     "seconds_median": float(np.median([c["seconds"] for c in cases]))})
    return rows


FAILURE_CAUSES = (
    ("scale only, arbitrary factor (no unit to snap to: the face's own size decides)",
     lambda c: c["rot_err_deg"] <= ROT_TOL_DEG and c["kind"] == "x"),
    ("scale only, m / cm / mm", lambda c: c["rot_err_deg"] <= ROT_TOL_DEG and c["kind"] != "x"),
    ("rotation 10-15 deg", lambda c: ROT_TOL_DEG < c["rot_err_deg"] <= 15.0),
    ("rotation 15-135 deg", lambda c: 15.0 < c["rot_err_deg"] <= 135.0),
    ("rotation over 135 deg (upside down, turned round)", lambda c: c["rot_err_deg"] > 135.0),
)


def failure_causes(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every failed case under the first cause of :data:`FAILURE_CAUSES` it matches, with the share
    of all cases, how many of them also have the scale wrong, and the meshes it happens on most."""
    cases = [(r["name"], c) for r in results for c in r["cases"]]
    hits: dict[str, list[tuple[str, dict]]] = {label: [] for label, _ in FAILURE_CAUSES}
    for name, c in cases:
        if not c["ok"]:
            label = next((lab for lab, test in FAILURE_CAUSES if test(c)), None)
            if label is not None:
                hits[label].append((name, c))
    out = []
    for label, hit in hits.items():
        top = sorted(Counter(name for name, _ in hit).items(), key=lambda kv: (-kv[1], kv[0]))[:3]
        out.append({"cause": label, "cases": len(hit), "share": len(hit) / max(len(cases), 1),
                    "scale_also_wrong": sum(c["scale_err"] > SCALE_TOL for _, c in hit),
                    "most_on": [{"mesh": n, "cases": k} for n, k in top]})
    return out


def _frames_lines(data: dict[str, Any]) -> list[str]:
    """The registered families' file-frame agreement beside the fit's error on their meshes."""
    frames = data.get("frames")
    if not frames:
        return []
    prefix = {"VOCAset": ("FLAME_sample", "FaceTalk_"), "BIWI_6": ("BIWI6_",), "Multiface": ("multiface_",)}
    parts, worst = [], None
    for fr in frames:
        parts.append(f"{fr['family']} median {fr['median_deg']:.1f} deg, max {fr['max_deg']:.1f} deg "
                     f"({fr['subjects']} subjects)")
        for r in data["meshes"]:
            stem = r["name"].removeprefix("BIWI6_").removeprefix("multiface_")
            if r.get("rotation_ref") == "known frame" and r["name"].startswith(prefix[fr["family"]]) \
                    and stem in fr["per_subject_deg"]:
                med = float(np.median([c["rot_err_deg"] for c in r["cases"]]))
                if worst is None or med > worst[0]:
                    worst = (med, r["name"], fr["per_subject_deg"][stem], fr["family"])
    text = ("File frames of the registered families, the rotation truth of their meshes (each subject rigidly fitted "
            "to its family's mean shape, same topology, no pose fit): " + "; ".join(parts) + ".")
    if worst is not None:
        text += (f" The registered mesh with the largest median rotation error, {worst[1]}, is "
                 f"{worst[2]:.1f} deg from the {worst[3]} mean in its file, and the pose fit's median error on it is "
                 f"{worst[0]:.1f} deg: the rest is the fit's.")
    return ["", text]


def markdown(data: dict[str, Any]) -> str:
    lines = ["| meshes | n | cases | rotation error median / p95 | scale error median | within 10 deg and 10 % "
             "| failed | of which unsure | confident but wrong | s per case |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in data["summary"]:
        lines.append(f"| {'**all**' if r['family'] == 'all' else r['family']} | {r['meshes']} | {r['cases']} | "
                     f"{r['rot_median']:.1f} / {r['rot_p95']:.1f} deg | {100 * r['scale_median']:.1f} % | "
                     f"{100 * r['ok_rate']:.1f} % | {100 * r['failure_rate']:.1f} % | {100 * r['unsure_rate']:.1f} % | "
                     f"{100 * r['confident_wrong_rate']:.1f} % | {r['seconds_median']:.2f} |")
    allr = data["summary"][-1]
    mouths = data["mouth"]
    found = sum(m["found"] for m in mouths)
    lm = [m["landmark_error_mm"] for m in mouths if "landmark_error_mm" in m]
    lm_ok = sum(e <= 5.0 for e in lm)
    t = data["timing"]
    met = lambda ok: "met" if ok else "**missed**"  # noqa: E731
    selfref = [r["name"] for r in data["meshes"] if r.get("scale_ref") == "self" or r.get("rotation_ref") == "self"]
    if selfref:
        lines += ["", "Reference frame measured on the file itself (consistency, not absolute truth): "
                  + ", ".join(selfref) + "."]
    weak = [(np.mean([c["ok"] for c in r["cases"]]), r["name"]) for r in data["meshes"]]
    weak = sorted((ok, name) for ok, name in weak if ok < 0.8)
    if weak:
        listed = ", ".join(f"{name} ({100 * ok:.0f} %)" for ok, name in weak)
        lines += ["", f"Meshes within the bounds on under 80 % of their poses: {listed}."]
    causes = failure_causes(data["meshes"])
    lines += ["", "Failed cases by cause (each under the first that applies):", "",
              "| cause | cases | of all cases | also scale wrong | most on |", "|---|---:|---:|---:|---|"]
    for c in causes:
        most = ", ".join(f"{m['mesh']} ({m['cases']})" for m in c["most_on"])
        also = c["scale_also_wrong"] if c["cause"].startswith("rotation") else "-"  # scale-only: all of them
        lines.append(f"| {c['cause']} | {c['cases']} | {100 * c['share']:.1f} % | {also} | {most} |")
    lines += _frames_lines(data)
    cal = data["settings"].get("calibrated_on")
    if cal:
        lines += ["", (f"The confidence ramps were calibrated on a run with {cal} (other rotations than "
                       f"this run's seed {data['settings']['seed']}).")]
    lines += ["", "| target | measured | |", "|---|---|---|",
              f"| rotation <= 10 deg and scale <= 10 % on >= 95 % of cases | {100 * allr['ok_rate']:.1f} % | "
              f"{met(allr['ok_rate'] >= 0.95)} |",
              f"| confident but wrong <= 1 % | {100 * allr['confident_wrong_rate']:.1f} % | "
              f"{met(allr['confident_wrong_rate'] <= 0.01)} |",
              f"| mouth found on every registered face, other topology and the slit bust | {found} / {len(mouths)} | "
              f"{met(found == len(mouths))} |",
              f"| mouth within 5 mm of the landmark 62/66 midpoint | {lm_ok} / {len(lm)} (max {max(lm):.1f} mm) | "
              f"{met(lm_ok == len(lm))} |",
              f"| alignment <= 2 s on the 47k scan, 2 cores | {t['best_s']:.2f} s wall, {t['cpu_s']:.2f} s CPU "
              f"(load average {t['loadavg']:.1f}) | {met(t['best_s'] <= 2.0)} |"]
    return "\n".join(lines)


def _measure(a: argparse.Namespace) -> dict[str, Any]:
    """The run the arguments ask for: the pose cases (and, unless --cases-only, the mouth checks and the
    timing), or with --checks-into only the checks and the timing added to a saved cases run."""
    if a.checks_into:
        data = json.loads(a.checks_into.read_text())
        data["mouth"], data["timing"], data["frames"] = mouth_checks(), timing(), frame_checks()
        return data
    cases = mesh_list(a.full)
    if a.only:
        keep = set(a.only.split(","))
        cases = [c for c in cases if c["name"] in keep]
    t0 = time.perf_counter()
    load0 = os.getloadavg()
    with get_context("spawn").Pool(a.jobs) as pool:
        results = []
        for r in pool.imap_unordered(run_mesh, [(c, a.rotations, a.seed) for c in cases]):
            results.append(r)
            ok = np.mean([c["ok"] for c in r["cases"]])
            print(f"{r['name']}: {100 * ok:.0f} % ok, load {r['loadavg']:.1f}", file=sys.stderr, flush=True)
    results.sort(key=lambda r: [c["name"] for c in cases].index(r["name"]))
    data = {"settings": {"rotations": a.rotations, "full": a.full, "seed": a.seed, "rot_tol_deg": ROT_TOL_DEG,
                         "scale_tol": SCALE_TOL, "calibrated_on": CALIBRATED_ON},
            "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                        "loadavg_start": load0, "loadavg_end": os.getloadavg(),
                        "wall_s": time.perf_counter() - t0},
            "meshes": results, "summary": summarise(results)}
    if a.merge_into:
        old = json.loads(a.merge_into.read_text())
        names = {r["name"] for r in results}
        merged = [r for r in old["meshes"] if r["name"] not in names] + results
        order = [c["name"] for c in mesh_list(old["settings"]["full"])]
        merged.sort(key=lambda r: order.index(r["name"]) if r["name"] in order else len(order))
        old["meshes"], old["summary"] = merged, summarise(merged)
        old.setdefault("reruns", []).append({"meshes": sorted(names), "machine": data["machine"]})
        data = old
    elif not a.cases_only:
        data["mouth"], data["timing"], data["frames"] = mouth_checks(), timing(), frame_checks()
    return data


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--rotations", type=int, default=50)
    ap.add_argument("--full", action="store_true", help="every VOCAset / BIWI_6 / Multiface subject")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", default=None, help="comma-separated mesh names")
    ap.add_argument("--update-readme", action="store_true", help="write the table into README.md from --json")
    ap.add_argument("--from-json", type=Path, default=None, help="print / write the table of an earlier run")
    ap.add_argument("--merge-into", type=Path, default=None,
                    help="rerun only --only meshes and replace them in this earlier JSON (mouth/timing kept)")
    ap.add_argument("--cases-only", action="store_true", help="skip the mouth checks and the timing (calibration)")
    ap.add_argument("--checks-into", type=Path, default=None,
                    help="run only the mouth checks and the timing and add them to this --cases-only JSON")
    a = ap.parse_args()
    if a.from_json:
        data = json.loads(a.from_json.read_text())
    else:
        if not MESHES.is_dir():
            print(f"skipped: {MESHES} not found (set SCANTALK_SHARED)")
            return 0
        data = _measure(a)
        if a.json:
            from scantalk.atomic import atomic_write_text

            atomic_write_text(a.json, json.dumps(data, indent=1))
    if "mouth" not in data:
        print(json.dumps(data["summary"], indent=1))
        return 0
    table = markdown(data)
    print(table)
    if a.update_readme:
        readme = ROOT / "README.md"
        text = readme.read_text()
        if README_BEGIN not in text:
            print("README.md has no pose-benchmark markers", file=sys.stderr)
            return 1
        head, rest = text.split(README_BEGIN, 1)
        _, tail = rest.split(README_END, 1)
        m = data["machine"]
        note = (f"\n_{data['settings']['rotations']} random poses per mesh, measured by `python benchmarks/align.py` "
                f"into `benchmarks/results/align.json` (load average {m['loadavg_start'][0]:.1f}-"
                f"{m['loadavg_end'][0]:.1f} on {m['cores']} cores during the pose cases; the timing row has its own); "
                "this table is printed from that file by `--from-json benchmarks/results/align.json --update-readme`._\n\n")
        readme.write_text(head + README_BEGIN + note + table + "\n" + README_END + tail)
    return 0


if __name__ == "__main__":
    sys.exit(main())
