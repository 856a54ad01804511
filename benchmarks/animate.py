"""End-to-end `scantalk animate` wall time and peak memory, split by stage.

Cases: 5 s and 60 s of real speech on the 5,023-vertex FLAME face, the 47k-vertex raw
head scan and the 134k-vertex statue scan (from ../shared), with the embedded default
model on the CPU. Each case runs in a fresh subprocess so its peak RSS is its own; the
operator cache is cold for the first case of each mesh and warm after.

    python benchmarks/animate.py [--json out.json] [--threads 2] [--quick]
"""

from __future__ import annotations

import argparse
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
    "head_scan_47k": "data/meshes/scans/head_scan_47k.obj",
    "igea_statue_134k": "data/meshes/scans/igea_statue_134k.ply",
}
SPEECH = [
    "data/audio/librispeech_198-209-0000.ogg",
    "data/audio/librispeech_3436-172162-0000.ogg",
    "data/audio/librispeech_5703-47212-0000.ogg",
]

CHILD = r"""
import json, resource, sys, time
import numpy as np
t0 = time.perf_counter()
import torch
torch.set_num_threads(int(sys.argv[4]))
from scantalk.pipeline import animate
from scantalk.data.audio import load_audio
import_s = time.perf_counter() - t0
mesh, seconds, out = sys.argv[1], float(sys.argv[2]), sys.argv[3]
clips = [load_audio(p) for p in json.loads(sys.argv[5])]
wave = np.concatenate(clips)
while wave.shape[0] < seconds * 16000:
    wave = np.concatenate([wave, wave])
wave = wave[: int(seconds * 16000)]
t1 = time.perf_counter()
anim = animate(mesh, (wave, 16000))
t2 = time.perf_counter()
anim.save(out, overwrite=True)
t3 = time.perf_counter()
r = anim.report
print(json.dumps({
    "import_s": import_s, "animate_s": t2 - t1, "export_s": t3 - t2,
    "timings": r["timings"], "frames": anim.num_frames, "vertices": anim.vertices.shape[1],
    "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
}))
"""


def run_case(mesh: Path, seconds: float, threads: int, cache_dir: Path) -> dict:
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = str(threads)
    env["SCANTALK_CACHE_DIR"] = str(cache_dir)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "anim.npz"
        proc = subprocess.run(
            [sys.executable, "-c", CHILD, str(mesh), str(seconds), str(out), str(threads),
             json.dumps([str(SHARED / s) for s in SPEECH])],
            env=env, capture_output=True, text=True, check=False,
        )
    if proc.returncode != 0:
        raise RuntimeError(f"case {mesh.name} {seconds}s failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--threads", type=int, default=2, help="BLAS/torch threads (default 2)")
    ap.add_argument("--quick", action="store_true", help="only the 5 s cases on FLAME and the 47k scan")
    ap.add_argument("--cases", default=None,
                    help="comma-separated MESH:SECONDS pairs, e.g. FLAME_sample:60,head_scan_47k:5 "
                         f"(meshes: {', '.join(MESHES)}); default: every mesh at 5 and 60 s")
    args = ap.parse_args()
    if not SHARED.exists():
        print(f"needs {SHARED} (real meshes and speech); skipping", file=sys.stderr)
        return 0
    if args.cases:
        plan = [(c.split(":")[0], float(c.split(":")[1])) for c in args.cases.split(",")]
    else:
        durations = [5.0] if args.quick else [5.0, 60.0]
        meshes = list(MESHES)[:2] if args.quick else list(MESHES)
        plan = [(m, d) for m in meshes for d in durations]
    cases = []
    seen: set[str] = set()
    with tempfile.TemporaryDirectory() as cache:
        for name, seconds in plan:
            rel = MESHES[name]
            cold = name not in seen
            seen.add(name)
            r = run_case(SHARED / rel, seconds, args.threads, Path(cache))
            t = r["timings"]
            row = {
                "mesh": name, "vertices": r["vertices"], "audio_s": seconds, "frames": r["frames"],
                "threads": args.threads, "total_s": r["animate_s"] + r["export_s"],
                "operators_s": t.get("operators_s"), "mesh_encoder_s": t.get("mesh_encoder_s"),
                "audio_encoder_s": t.get("audio_encoder_s"), "decoder_s": t.get("decoder_s"),
                "other_s": r["animate_s"] - sum(t.get(k, 0.0) for k in
                                                ("operators_s", "mesh_encoder_s", "audio_encoder_s", "decoder_s")),
                "export_npz_s": r["export_s"], "import_s": r["import_s"],
                "real_time_factor": (r["animate_s"] + r["export_s"]) / seconds,
                "peak_rss_mb": r["peak_rss_mb"],
                "operator_cache": "cold" if cold else "warm",
            }
            cases.append(row)
            print(
                f"{name:18s} V={row['vertices']:6d} audio={seconds:5.0f}s T={row['frames']:5d} "
                f"total={row['total_s']:7.2f}s (ops {row['operators_s']:.2f}, mesh-enc {row['mesh_encoder_s']:.2f}, "
                f"audio {row['audio_encoder_s']:.2f}, dec {row['decoder_s']:.2f}, other {row['other_s']:.2f}, "
                f"npz {row['export_npz_s']:.2f}) RTF={row['real_time_factor']:.2f} peak={row['peak_rss_mb']:.0f} MB "
                f"[{row['operator_cache']} cache]",
                flush=True,
            )
    if args.json:
        args.json.write_text(json.dumps({"cases": cases}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
