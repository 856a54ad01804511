"""How much a shorter Whisper window changes the default model's OUTPUT, and what it saves.

    python benchmarks/whisper_window.py [--json PATH] [--positions 250 500 750 1000]
    python benchmarks/whisper_window.py --report benchmarks/results/whisper_window.json [--update-readme]

The default model's Whisper encoder always encodes a full 30 s padded window (1500 positions), as
its training features do. For a clip that fits in a shorter window, ``inference_positions`` (see
:class:`scantalk.nn.audio.whisper.WhisperScanTalkEncoder`) encodes one window of that many
positions instead (the first positional embeddings). This script runs the embedded default model
on FLAME_sample (5,023 vertices, operators precomputed) for real speech clips of ../shared, once
with the full window and once per shorter window, and reports, in millimetres:

* ``max_mm``: the largest per-vertex displacement difference (Euclidean, over frames and vertices),
* ``rms_mm``: the RMS of that difference,
* beside the motion itself: ``motion_rms_mm`` (RMS of the full-window displacement from the
  template) and ``motion_dev_rms_mm`` (RMS of its deviation from each vertex's mean over time:
  the animation without the static offset),
* ``audio_s``: the audio-encoder time (1 thread, best of 3), full window vs shorter.

JSON: ``{"cases": [{"clip", "seconds", "frames", "positions", "max_mm", "rms_mm", "motion_rms_mm",
"motion_dev_rms_mm", "audio_s", "full_audio_s", "load_average"}], ...}``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_report, save_json  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SCANTALK_SHARED", REPO.parent / "shared"))
MESH = SHARED / "data/meshes/flame/FLAME_sample.ply"
CLIPS = ["voca_test_sentence.wav", "vocaset_FaceTalk_170725_00137_TA_sentence01.wav",
         "meshtalk_example_sentence.wav", "librispeech_198-209-0000.ogg"]
FPS = 30.0
#: adopt a shorter window by default only below this fraction of the motion RMS
NEGLIGIBLE = 0.02


def _best(fn: Any, repeats: int = 3) -> float:
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def measure(positions: list[int]) -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)
    from scantalk.assets import default_model_path
    from scantalk.data.audio import load_audio
    from scantalk.frames import num_frames
    from scantalk.geometry.io import read_mesh
    from scantalk.nn.checkpoint import load_model
    from scantalk.nn.inference import model_operators

    mesh = read_mesh(MESH)
    model = load_model(default_model_path()).eval()
    ops = model.prepare_operators(model_operators(model, mesh.vertices, mesh.faces))
    tmpl = torch.from_numpy(mesh.vertices).float()
    enc = model.audio_encoder
    cases = []
    with torch.no_grad():
        geom = model.encode_mesh(tmpl, ops)
        for clip in CLIPS:
            path = SHARED / "data/audio" / clip
            if not path.exists():
                continue
            wav = torch.from_numpy(load_audio(path)).float()
            frames = num_frames(int(wav.shape[0]), FPS)

            def run(p: int | None) -> torch.Tensor:
                enc.inference_positions = p
                return model.decode(geom, model.encode_audio(wav[None], frames)[0], ops)

            def audio_time(p: int | None) -> float:
                enc.inference_positions = p
                return _best(lambda: model.encode_audio(wav[None], frames))

            full = run(None)
            full_t = audio_time(None)
            motion = full.norm(dim=-1)
            dev = (full - full.mean(0, keepdim=True)).norm(dim=-1)
            for p in positions:
                if wav.shape[0] > 2 * p * 160:
                    continue  # the clip does not fit: the full window is used anyway
                diff = (run(p) - full).norm(dim=-1)
                cases.append({
                    "clip": clip, "seconds": wav.shape[0] / 16000.0, "frames": frames, "positions": p,
                    "max_mm": 1e3 * float(diff.max()), "rms_mm": 1e3 * float(diff.square().mean().sqrt()),
                    "motion_rms_mm": 1e3 * float(motion.square().mean().sqrt()),
                    "motion_dev_rms_mm": 1e3 * float(dev.square().mean().sqrt()),
                    "audio_s": audio_time(p), "full_audio_s": full_t, "load_average": os.getloadavg()[0],
                })
                print(json.dumps(cases[-1]), file=sys.stderr, flush=True)
            enc.inference_positions = None
    return {"cases": cases, "mesh": "FLAME_sample", "fps": FPS, "threads": 1,
            "model": "embedded default model (Whisper tiny.en)", "negligible_fraction": NEGLIGIBLE}


def render(r: dict[str, Any]) -> str:
    """The README section (markdown table + verdict) of one saved run."""
    lines = ["| clip | s | window positions (s) | max diff mm | RMS diff mm | motion RMS mm | motion RMS about the mean mm "
             "| RMS diff / motion RMS about the mean | audio encoder s (30 s window) | load |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    worst = 0.0
    for c in r["cases"]:
        frac = c["rms_mm"] / c["motion_dev_rms_mm"]
        worst = max(worst, frac)
        lines.append(f"| {c['clip']} | {c['seconds']:.1f} | {c['positions']} ({c['positions'] / 50:.0f}) | "
                     f"{c['max_mm']:.3f} | {c['rms_mm']:.3f} | {c['motion_rms_mm']:.3f} | {c['motion_dev_rms_mm']:.3f} | "
                     f"{100 * frac:.1f} % | {c['audio_s']:.2f} ({c['full_audio_s']:.2f}) | {c['load_average']:.1f} |")
    lim = r["negligible_fraction"]
    lines.append("")
    lines.append(f"Largest RMS difference: {100 * worst:.1f} % of the motion about the mean (negligible means "
                 f"< {100 * lim:.0f} %): the shorter window is "
                 + ("negligible" if worst < lim else "NOT negligible, so the default stays the full 30 s window "
                    "(``inference_positions`` is an opt-in)") + ".")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--positions", type=int, nargs="+", default=[250, 500, 750, 1000])
    ap.add_argument("--report", type=Path, help="print the README section of a saved run and exit")
    ap.add_argument("--update-readme", action="store_true", help="with --report: write it into README.md")
    args = ap.parse_args(argv)
    if args.report:
        return print_report(args.report, render, "whisper-window", update=args.update_readme)
    if not MESH.exists():
        print(f"benchmark mesh not found (set SCANTALK_SHARED): {MESH}", file=sys.stderr)
        return 2
    result = measure(args.positions)
    if args.json:
        save_json(args.json, result)
    print(render(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
