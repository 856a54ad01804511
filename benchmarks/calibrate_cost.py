"""Calibrate the time/memory model behind the ``--max-vertices`` refusal (``scantalk.cost``).

Runs ``scantalk.animate`` (default model, 1 thread, cold operator cache) in a fresh process per
case, and records per stage the CPU seconds (the stage's wall time x the process's CPU/wall ratio,
so that a loaded machine does not inflate them) and the peak RSS. Fits

    cpu_s  = fixed + per_vertex * V + per_vertex_frame * V * T + per_window * windows
    rss_mb = base + per_vertex_mb * V + per_vertex_frame_mb * V * T

and writes the constants, with the measurements they came from, to
``src/scantalk/assets/cost_model.json``; then prints each case's estimate beside its measurement.

    python benchmarks/calibrate_cost.py [--cases FLAME_sample:5,FLAME_sample:30,head_scan_47k:5]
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
mesh, seconds, speech = sys.argv[1], float(sys.argv[2]), sys.argv[3]
from scantalk.pipeline import animate
from scantalk.data.audio import load_audio
w = load_audio(speech)
while w.shape[0] < seconds * 16000:
    w = np.concatenate([w, w])
w = w[: int(seconds * 16000)]
base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
c0, t0 = time.process_time(), time.perf_counter()
anim = animate(mesh, (w, 16000), threads=1)
cpu, wall = time.process_time() - c0, time.perf_counter() - t0
print(json.dumps({"cpu_s": cpu, "wall_s": wall, "timings": anim.report["timings"],
                  "vertices": int(anim.vertices.shape[1]), "frames": int(anim.num_frames),
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                  "rss_before_mb": base_rss, "load": os.getloadavg()[0]}))
"""


def run_case(mesh: str, seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "SCANTALK_CACHE_DIR": cache, "PYTHONPATH": str(ROOT / "src")}
        whisper = Path(os.environ.get("SCANTALK_WHISPER_CACHE", Path.home() / ".cache/scantalk/whisper"))
        if whisper.is_dir():  # the Whisper conversion is not what is calibrated: reuse it
            (Path(cache) / "whisper").symlink_to(whisper)
        proc = subprocess.run([sys.executable, "-c", CHILD, str(SHARED / MESHES[mesh]), str(seconds), str(SHARED / SPEECH)],
                              env=env, capture_output=True, text=True)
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
    return {
        "cpu_fixed_s": 3.0,  # interpreter, torch, model loading on one quiet core (see README start-up rows)
        "cpu_per_vertex_s": per_vertex,
        "cpu_per_vertex_frame_s": per_vertex_frame,
        "cpu_per_window_s": per_window,
        "rss_base_mb": float(max(mem[0], 300.0)),
        "rss_per_vertex_mb": float(max(mem[1], 0.0)),
        "rss_per_vertex_frame_mb": float(max(mem[2], 12e-6)),  # at least the (T, V, 3) float32 output
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="FLAME_sample:5,FLAME_sample:30,thanos:5,head_scan_47k:5")
    ap.add_argument("--check-only", action="store_true", help="measure and compare with the stored model, do not refit")
    args = ap.parse_args()
    rows = []
    for case in args.cases.split(","):
        mesh, sec = case.split(":")
        print(f"[{mesh} {sec} s] ...", file=sys.stderr, flush=True)
        rows.append(run_case(mesh, float(sec)))
        print(json.dumps({k: rows[-1][k] for k in ("mesh", "vertices", "frames", "cpu_s", "wall_s", "peak_rss_mb",
                                                     "load")}), file=sys.stderr, flush=True)
    if not args.check_only:
        consts = fit(rows)
        doc = {"constants": consts, "measured": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
               "how": "benchmarks/calibrate_cost.py: scantalk.animate, default model, 1 thread, cold operator cache, "
                      "one fresh process per case; stage CPU = stage wall x process CPU/wall",
               "cases": [{k: r[k] for k in ("mesh", "vertices", "frames", "cpu_s", "wall_s", "peak_rss_mb", "load")}
                         for r in rows]}
        OUT.write_text(json.dumps(doc, indent=2) + "\n")
    sys.path.insert(0, str(ROOT / "src"))
    from scantalk.cost import estimate_cost

    for r in rows:
        est = estimate_cost(r["vertices"], r["frames"], threads=1, load=r["load"], cores=2)
        print(f"{r['mesh']:18s} V={r['vertices']:6d} T={r['frames']:5d}: wall {r['wall_s']:6.1f} s, estimate "
              f"{est['seconds']:6.1f} s ({est['seconds'] / r['wall_s']:.2f}x); CPU {r['cpu_s']:6.1f} s, estimate "
              f"{est['cpu_seconds']:6.1f} s ({est['cpu_seconds'] / r['cpu_s']:.2f}x); RSS {r['peak_rss_mb']:6.0f} MB, "
              f"estimate {est['memory_mb']:6.0f} MB ({est['memory_mb'] / r['peak_rss_mb']:.2f}x); load {r['load']:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
