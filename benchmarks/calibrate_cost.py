"""Calibrate the time/memory model behind the ``--max-vertices`` refusal (``scantalk.cost``), then check it.

Calibration: runs ``scantalk.animate`` (default model, torch engine, 1 thread, cold operator cache)
in a fresh process per case, and records per stage the CPU seconds (the stage's wall time x the
process's CPU/wall ratio, so that a loaded machine does not inflate them) and the peak RSS. Fits

    cpu_s  = fixed + per_vertex * V + per_vertex_frame * V * T + per_window * windows
    rss_mb = base + per_vertex_mb * V + per_vertex_frame_mb * V * T

Check: runs every case again as a user does (automatic threads and engine, cold operator cache)
and compares the wall time and peak memory with the estimate made for that run's thread plan and
load (target: within 1.5x). Both go, with the measurements, to ``src/scantalk/assets/cost_model.json``.

    python benchmarks/calibrate_cost.py [--cases FLAME_sample:5,FLAME_sample:30,head_scan_47k:5]
    python benchmarks/calibrate_cost.py --report [--update-readme]   # the README line from the JSON
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SCANTALK_SHARED", ROOT.parent / "shared"))
MESHES = {
    "FLAME_sample": "data/meshes/flame/FLAME_sample.ply",
    "thanos": "data/meshes/other_topologies/thanos.ply",
    "head_scan_47k": "data/meshes/scans/head_scan_47k.obj",
    "igea_statue_134k": "data/meshes/scans/igea_statue_134k.ply",
}
SPEECH = "data/audio/librispeech_198-209-0000.ogg"
OUT = ROOT / "src/scantalk/assets/cost_model.json"

CHILD = r"""
import json, os, resource, sys, time
import numpy as np
mesh, seconds, speech, threads, engine = sys.argv[1], float(sys.argv[2]), sys.argv[3], int(sys.argv[4]), sys.argv[5]
from scantalk.pipeline import animate
from scantalk.data.audio import load_audio
w = load_audio(speech)
while w.shape[0] < seconds * 16000:
    w = np.concatenate([w, w])
w = w[: int(seconds * 16000)]
base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
c0, t0 = time.process_time(), time.perf_counter()
from scantalk.cost import estimate_cost
from scantalk.runtime import decide_threads
plan = decide_threads(threads or None)
anim = animate(mesh, (w, 16000), threads=plan, engine=engine)
cpu, wall = time.process_time() - c0, time.perf_counter() - t0
print(json.dumps({"cpu_s": cpu, "wall_s": wall, "timings": anim.report["timings"],
                  "vertices": int(anim.vertices.shape[1]), "frames": int(anim.num_frames),
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                  "rss_before_mb": base_rss, "load": os.getloadavg()[0], "start_load": plan.load,
                  "threads": plan.threads, "frame_workers": plan.frame_workers,
                  "engine": anim.report["runtime"]["engine"]}))
"""


def run_case(mesh: str, seconds: float, threads: int = 1, engine: str = "torch") -> dict:
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "SCANTALK_CACHE_DIR": cache, "PYTHONPATH": str(ROOT / "src")}
        whisper = Path(os.environ.get("SCANTALK_WHISPER_CACHE", Path.home() / ".cache/scantalk/whisper"))
        if whisper.is_dir():  # the Whisper conversion is not what is calibrated: reuse it
            (Path(cache) / "whisper").symlink_to(whisper)
        proc = subprocess.run([sys.executable, "-c", CHILD, str(SHARED / MESHES[mesh]), str(seconds), str(SHARED / SPEECH),
                               str(threads), engine], env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-3000:])
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    r.update(mesh=mesh, audio_s=seconds)
    return r


def fit(rows: list[dict]) -> dict:
    import numpy as np

    # CPU seconds per stage: wall x (process CPU / wall), so that waiting for the CPU is not counted
    for r in rows:
        ratio = min(1.0, r["cpu_s"] / r["wall_s"])
        t = r["timings"]
        r["ops_cpu_s"] = t["operators_s"] * ratio
        r["dec_cpu_s"] = (t["decoder_s"] + t["mesh_encoder_s"]) * ratio
        r["aud_cpu_s"] = t["audio_encoder_s"] * ratio
        r["other_cpu_s"] = r["cpu_s"] - r["ops_cpu_s"] - r["dec_cpu_s"] - r["aud_cpu_s"]
    v = np.array([r["vertices"] for r in rows], float)
    vt = np.array([r["vertices"] * r["frames"] for r in rows], float)
    per_vertex = float(np.linalg.lstsq(v[:, None], [r["ops_cpu_s"] + r["other_cpu_s"] for r in rows], rcond=None)[0][0])
    per_vertex_frame = float(np.linalg.lstsq(vt[:, None], [r["dec_cpu_s"] for r in rows], rcond=None)[0][0])
    per_window = float(np.mean([r["aud_cpu_s"] / max(1.0, r["timings"]["windows"]) for r in rows]))
    a = np.stack([np.ones_like(v), v, vt], 1)
    mem = np.linalg.lstsq(a, [r["peak_rss_mb"] for r in rows], rcond=None)[0]
    windows = np.array([max(1.0, r["timings"]["windows"]) for r in rows])
    resid = np.array([r["cpu_s"] for r in rows]) - per_vertex * v - per_vertex_frame * vt - per_window * windows
    return {
        "cpu_fixed_s": float(max(resid.mean(), 0.0)),  # what the per-size terms leave over, on average
        "cpu_per_vertex_s": per_vertex,
        "cpu_per_vertex_frame_s": per_vertex_frame,
        "cpu_per_window_s": per_window,
        "rss_base_mb": float(max(mem[0], 300.0)),
        "rss_per_vertex_mb": float(max(mem[1], 0.0)),
        "rss_per_vertex_frame_mb": float(max(mem[2], 12e-6)),  # at least the (T, V, 3) float32 output
    }


MARK_START, MARK_END = "<!-- cost-check:start -->", "<!-- cost-check:end -->"


def report(doc: dict) -> str:
    """The README sentence of the stored check."""
    checks = doc.get("checks", [])
    if not checks:
        return "The cost model has not been checked yet (`python benchmarks/calibrate_cost.py`)."
    wall = [c["wall_ratio"] for c in checks]
    mem = [c["memory_ratio"] for c in checks]
    ok = all(1 / 1.5 <= r <= 1.5 for r in wall + mem)
    cases = ", ".join(f"{c['mesh']} ({c['vertices']} v, {c['frames']} frames, {c['engine']})" for c in checks)
    return (f"Checked {doc['checked']} on {cases}, as a user runs them (automatic threads and engine, cold operator "
            f"cache): estimated / measured wall time {min(wall):.2f}-{max(wall):.2f}, peak memory "
            f"{min(mem):.2f}-{max(mem):.2f} (target: within 1.5x either way: {'met' if ok else 'missed'}).")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="FLAME_sample:5,FLAME_sample:30,thanos:5,head_scan_47k:5")
    ap.add_argument("--check-only", action="store_true", help="measure and compare with the stored model, do not refit")
    ap.add_argument("--report", action="store_true", help="print the README line of the stored check and exit")
    ap.add_argument("--update-readme", action="store_true", help="with --report: write it into README.md")
    args = ap.parse_args()
    if args.report:
        line = report(json.loads(OUT.read_text()))
        print(line)
        if args.update_readme:
            readme = ROOT / "README.md"
            text = readme.read_text()
            a, b = text.index(MARK_START) + len(MARK_START), text.index(MARK_END)
            readme.write_text(text[:a] + "\n" + line + "\n" + text[b:])
        return 0
    cases = [(m, float(sec)) for m, sec in (c.split(":") for c in args.cases.split(","))]
    doc = json.loads(OUT.read_text()) if args.check_only else None
    if doc is None:
        rows = []
        for mesh, sec in cases:
            print(f"[calibrate {mesh} {sec:g} s] ...", file=sys.stderr, flush=True)
            rows.append(run_case(mesh, sec))
        doc = {"constants": fit(rows), "measured": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
               "how": "benchmarks/calibrate_cost.py: scantalk.animate, default model, torch engine, 1 thread, cold "
                      "operator cache, one fresh process per case; stage CPU = stage wall x process CPU/wall",
               "cases": [{k: r[k] for k in ("mesh", "vertices", "frames", "cpu_s", "wall_s", "peak_rss_mb", "load")}
                         for r in rows]}
        OUT.write_text(json.dumps(doc, indent=2) + "\n")
    sys.path.insert(0, str(ROOT / "src"))
    import scantalk.cost as cost

    cost.cost_constants.cache_clear()
    checks = []
    for mesh, sec in cases:
        print(f"[check {mesh} {sec:g} s] ...", file=sys.stderr, flush=True)
        r = run_case(mesh, sec, threads=0, engine="auto")
        est = cost.estimate_cost(r["vertices"], r["frames"], load=r["start_load"], cores=len(os.sched_getaffinity(0)))
        checks.append({"mesh": mesh, "vertices": r["vertices"], "frames": r["frames"], "engine": r["engine"],
                       "threads": r["threads"], "frame_workers": r["frame_workers"], "load": r["start_load"],
                       "wall_s": r["wall_s"], "estimate_s": est["seconds"], "wall_ratio": est["seconds"] / r["wall_s"],
                       "peak_rss_mb": r["peak_rss_mb"], "estimate_mb": est["memory_mb"],
                       "memory_ratio": est["memory_mb"] / r["peak_rss_mb"]})
        c = checks[-1]
        print(f"{mesh:18s} V={c['vertices']:6d} T={c['frames']:5d} {c['engine']:5s}: wall {c['wall_s']:6.1f} s, "
              f"estimate {c['estimate_s']:6.1f} s ({c['wall_ratio']:.2f}x); RSS {c['peak_rss_mb']:6.0f} MB, estimate "
              f"{c['estimate_mb']:6.0f} MB ({c['memory_ratio']:.2f}x); load {c['load']:.1f}", flush=True)
    doc["checks"] = checks
    doc["checked"] = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    OUT.write_text(json.dumps(doc, indent=2) + "\n")
    print(report(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
