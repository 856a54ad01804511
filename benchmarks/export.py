"""Export benchmark: 150 frames of a 5,023-vertex face to every format; sizes, times, video ms/frame.

    python benchmarks/export.py [--frames 150] [--json results.json] [--mesh FLAME_sample.ply]

Uses ../shared/data/meshes/flame/FLAME_sample.ply when present (else a 5,120-face-ish sphere).
The motion is a smooth, 40-component random deformation of the lower face (harder for glTF's
PCA than real speech, which is lower-rank), amplitude ~3 mm.

Every format is written once on a 3-frame animation first (imports, lazy library loading), then
timed ``--repeats`` times (best kept; the videos once each, they take seconds). ``--report JSON``
prints the README's export table from a saved run.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def load_mesh(path: Path | None) -> tuple[np.ndarray, np.ndarray, str]:
    default = ROOT.parent / "shared" / "data" / "meshes" / "flame" / "FLAME_sample.ply"
    p = path or default
    if p.exists():
        import trimesh

        m = trimesh.load(p, process=False)
        return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64), p.name
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=5, radius=0.1)  # 10,242 vertices
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64), "icosphere(5)"


def motion(v0: np.ndarray, f: np.ndarray, frames: int, rank: int = 40) -> np.ndarray:
    import scipy.sparse as sp

    from scantalk.export.render import incidence_matrix

    rng = np.random.default_rng(0)
    a = incidence_matrix(f, v0.shape[0])
    a = a @ a.T
    a = sp.diags(1.0 / np.asarray(a.sum(1)).ravel()) @ a
    fields = rng.normal(size=(v0.shape[0], 3 * rank))
    for _ in range(10):
        fields = a @ fields
    fields = fields.reshape(v0.shape[0], 3, rank).transpose(2, 0, 1)
    lower = np.clip((0.0 - v0[:, 1]) / 0.08, 0, 1)[None, :, None]
    fields = fields * lower * (0.003 / np.abs(fields).max())
    w = np.cumsum(rng.normal(size=(frames, rank)), 0)
    w /= np.abs(w).max()
    return (v0[None] + np.einsum("tk,kvc->tvc", w, fields)).astype(np.float32)


LABELS = [("npz", "npz"), ("pc2", "PC2"), ("mdd", "MDD"), ("ply", "PLY sequence (binary)"), ("obj", "OBJ sequence"),
          ("glb", "GLB"), ("gltf", "glTF"), ("usdc", "USD binary"), ("usda", "USDA"), ("mp4 1 view", "MP4, one 512x512 view"),
          ("mp4 2 views", "MP4, two 512x512 views")]


def report(result: dict) -> str:
    """The README's export table, from a saved ``--json`` result."""
    rows = {r["format"]: r for r in result["rows"]}
    lines = ["| format | time (best of runs) | size | notes |", "|---|---:|---:|---|"]
    for key, label in LABELS:
        r = rows.get(key)
        if r is None:
            continue
        notes = []
        if "gltf_targets" in r:
            notes.append(f"{r['gltf_targets']} morph targets, max error {r['gltf_max_error_mm']:.2f} mm")
        if "render_ms_per_frame" in r:
            notes.append(f"{r['render_ms_per_frame']:.0f} ms per frame rendering, {r['frames']} frames")
        lines.append(f"| {label} | {r['seconds']:.3g} s ({r.get('runs', 1)}) | {r['bytes'] / 1e6:.1f} MB | "
                     f"{'; '.join(notes)} |")
    load = result.get("load_average", {})
    start, end = load.get("start", [float("nan")])[0], load.get("end", [float("nan")])[0]
    lines += ["", f"{result['frames']} frames of the {result['vertices']:,}-vertex {result['mesh']}; load average "
              f"{start:.1f} at the start, {end:.1f} at the end ({load.get('cpus')} cores)."]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--mesh", type=Path, default=None)
    ap.add_argument("--video-frames", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per format (best kept; videos: 1)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--report", type=Path, metavar="JSON", help="print the README table of a saved run and exit")
    ap.add_argument("--update-readme", action="store_true", help="with --report: write it into README.md")
    args = ap.parse_args()
    if args.report:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from _common import print_report

        return print_report(args.report, report, "export-benchmark", update=args.update_readme)
    load_start = list(os.getloadavg())

    import soundfile as sf

    from scantalk.animation import Animation
    from scantalk.export import write_animation

    v0, f, name = load_mesh(args.mesh)
    verts = motion(v0, f, args.frames)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        sr = 16000
        wav = out / "speech.wav"
        t = np.arange(int(args.frames / 30 * sr)) / sr
        sf.write(wav, (0.2 * np.sin(2 * np.pi * 180 * t)).astype(np.float32), sr)
        cases = [("npz", "a.npz", {}), ("obj", "obj/", {"format": "obj"}),
                 ("ply", "ply/", {"format": "ply"}), ("pc2", "a.pc2", {}), ("mdd", "a.mdd", {}),
                 ("gltf", "a.gltf", {}), ("glb", "a.glb", {}), ("usdc", "a.usd", {}),
                 ("usda", "a.usda", {}),
                 ("mp4 1 view", "a.mp4", {"size": 512}),
                 ("mp4 2 views", "b.mp4", {"size": 512, "side_view": True})]
        warm = out / "warm"
        warm.mkdir()
        for label, fname, opts in cases:  # warm-up: imports and lazy library loading, not timed
            write_animation(warm / fname, Animation(verts[:3], f, 30.0, audio_path=str(wav)), **opts)
        for label, fname, opts in cases:
            vv = verts[: args.video_frames] if label.startswith("mp4") else verts
            runs = 1 if label.startswith("mp4") else max(1, args.repeats)
            times = []
            for _ in range(runs):
                t0 = time.perf_counter()
                # unchecked record: the write (timed) includes the one validation pass, as a user's call would
                res = write_animation(out / fname, Animation(vv, f, 30.0, audio_path=str(wav)), overwrite=True, **opts)
                times.append(time.perf_counter() - t0)
            dt = min(times)
            row = {"format": label, "seconds": round(dt, 3), "runs": runs, "bytes": res.size_bytes,
                   "files": len(res.files), "frames": int(vv.shape[0])}
            if "targets" in res.info:
                row["gltf_targets"] = res.info["targets"]
                row["gltf_max_error_mm"] = round(res.info["max_error"] * 1000, 4)
            if "ms_per_frame_render" in res.info:
                row["render_ms_per_frame"] = round(res.info["ms_per_frame_render"], 1)
                row["total_ms_per_frame"] = round(res.info["ms_per_frame_total"], 1)
            rows.append(row)
            extra = ", ".join(f"{k}={row[k]}" for k in row
                              if k not in ("format", "seconds", "bytes", "files", "frames"))
            print(f"{label:12s} {dt:7.3f} s {res.size_bytes / 1e6:9.2f} MB  {extra}", flush=True)
    result = {"mesh": name, "vertices": int(v0.shape[0]), "faces": int(f.shape[0]),
              "frames": args.frames, "rows": rows,
              "load_average": {"start": load_start, "end": list(os.getloadavg()), "cpus": os.cpu_count()}}
    if args.json:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from _common import save_json

        save_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
