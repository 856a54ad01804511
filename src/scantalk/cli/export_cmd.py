"""`scantalk export ANIM.npz -o OUT.ext`: re-export a saved animation to another format."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from scantalk.export import detect_format, supported_formats, write_animation
from scantalk.export.npz import read_npz


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "export",
        help="convert an animation .npz (from `scantalk animate`) to OBJ/PLY, PC2, MDD, glTF, USD or MP4",
        description=(
            "Read an animation written by `scantalk animate -o ANIM.npz` (vertices, faces, fps, "
            "audio_path) and write it in the format chosen by the extension of -o or --format: "
            f"{supported_formats()}. The audio recorded in the npz is used unless --audio is given."
        ),
    )
    p.add_argument("animation", type=Path, help="input .npz (vertices (T,V,3), faces, fps)")
    p.add_argument("-o", "--output", type=Path, required=True,
                   help="output file, folder (with --format obj|ply) or pattern like frame_%%04d.ply")
    p.add_argument("--format", default=None, help="force the output format (npz, obj, ply, pc2, "
                   "mdd, gltf, glb, usd, mp4)")
    p.add_argument("--audio", type=Path, default=None, help="audio file to reference / mux")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.add_argument("--fps", type=float, default=None, help="override the frame rate")
    g = p.add_argument_group("video (.mp4)")
    g.add_argument("--size", type=int, nargs="+", default=[512], metavar="PX",
                   help="view size: one value (square) or WIDTH HEIGHT (default 512)")
    g.add_argument("--side-view", action="store_true", help="add a profile view")
    g.add_argument("--forward", type=float, nargs=3, default=(0.0, 0.0, 1.0),
                   help="direction the face looks in the file's frame (default 0 0 1)")
    g.add_argument("--up", type=float, nargs=3, default=(0.0, 1.0, 0.0),
                   help="up direction in the file's frame (default 0 1 0)")
    g = p.add_argument_group("glTF (.gltf/.glb)")
    g.add_argument("--max-error", type=float, default=None,
                   help="PCA reconstruction bound in the file's units (default 3e-4 x head size)")
    g.add_argument("--max-targets", type=int, default=64, help="cap on morph targets")
    g = p.add_argument_group("USD")
    g.add_argument("--meters-per-unit", type=float, default=1.0,
                   help="stage metersPerUnit (1.0 when the vertices are in metres)")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    return p


def run(args: argparse.Namespace) -> int:
    anim = read_npz(args.animation)
    fmt = detect_format(args.output, args.format)
    audio_path = args.audio
    if audio_path is None and anim.audio_path:
        candidate = Path(anim.audio_path)
        if not candidate.is_absolute() and not candidate.exists():
            candidate = args.animation.parent / candidate
        audio_path = candidate if candidate.exists() else None
    # An audio file (given, or recorded and still there) is used instead of the embedded waveform.
    anim = replace(
        anim, fps=args.fps or anim.fps, audio_path=str(audio_path) if audio_path is not None else None,
        audio=anim.audio if audio_path is None else None,
    )
    opts: dict = {}
    if fmt.name == "mp4":
        size = args.size if len(args.size) == 2 else [args.size[0], args.size[0]]
        opts.update(size=tuple(size), side_view=args.side_view, forward=tuple(args.forward),
                    up=tuple(args.up))
    elif fmt.name in ("gltf", "glb"):
        opts.update(max_error=args.max_error, max_targets=args.max_targets)
    elif fmt.name == "usd":
        opts.update(meters_per_unit=args.meters_per_unit)
    res = write_animation(args.output, anim, format=args.format, overwrite=args.overwrite, **opts)
    summary = {"output": str(res.path), "format": res.format, "files": len(res.files),
               "bytes": res.size_bytes, "notes": res.notes, **res.info}
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(f"wrote {res.path} ({res.format}, {len(res.files)} file(s), "
              f"{res.size_bytes / 1e6:.2f} MB)")
        for note in res.notes:
            print(f"  note: {note}")
    return 0
