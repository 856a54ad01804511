"""`scantalk animate MESH [AUDIO] -o OUT`: any face mesh + speech -> an animation file."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from scantalk.errors import ConfigError, ExportError


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "animate",
        help="animate a face mesh from speech",
        description=(
            "Animate any face mesh (registered, remeshed or a raw scan) from speech. The output keeps "
            "the input's frame, units and vertex order; its format follows the extension of -o "
            "(.npz, .pc2, .mdd, .glb, .gltf, .usd/.usda/.usdc, .mp4, or a folder for an OBJ/PLY sequence)."
        ),
    )
    p.add_argument("mesh", type=Path, help="face mesh: OBJ, PLY, OFF or STL (any units; y up, +z front expected)")
    p.add_argument("audio", type=Path, nargs="?", help="speech: wav, flac, ogg or mp3, any rate and channels")
    p.add_argument("-o", "--output", type=Path, required=True, help="output file (format from its extension)")
    p.add_argument("--text", help="synthesise this text with espeak-ng instead of reading AUDIO")
    p.add_argument("--voice", default=None, help="espeak-ng voice for --text (default en-us)")
    p.add_argument("--format", default=None, help="force an output format (npz, pc2, mdd, glb, gltf, usd, mp4, obj, ply)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.add_argument("--model", default=None, help="checkpoint directory or published .pth.tar (default: the embedded model)")
    p.add_argument("--fps", type=float, default=30.0, help="output frame rate (default 30)")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda (default cpu)")
    g = p.add_argument_group("putting the mesh into the model frame (metres, y up, +z front)")
    g.add_argument("--scale", type=float, default=None, help="factor from the mesh's units to metres")
    g.add_argument("--units", choices=["m", "cm", "mm"], default=None, help="the mesh's units (default: guessed)")
    g.add_argument("--up", default=None, help="the mesh's up axis, e.g. +z (default +y)")
    g.add_argument("--forward", default=None, help="the axis the face looks along, e.g. -y (default +z)")
    g.add_argument("--transform", type=Path, default=None, help="text or .npy file with a 4x4 mesh-to-model matrix")
    g.add_argument("--auto-orient", action="store_true", help="rotate open face masks whose normals do not face +z")
    g.add_argument("--no-repair", action="store_true", help="skip scan repair (not recommended for scans)")
    g.add_argument("--max-vertices", type=int, default=250_000, help="refuse larger meshes (default 250000)")
    a = p.add_argument_group("audio windows")
    a.add_argument("--window", type=float, default=20.0, help="audio window in seconds (default 20)")
    a.add_argument("--overlap", type=float, default=1.0, help="cross-faded overlap in seconds (default 1)")
    v = p.add_argument_group("video (.mp4)")
    v.add_argument("--side-view", action="store_true", help="render a side view beside the front view")
    v.add_argument("--size", type=int, nargs="+", default=None, metavar="PX",
                   help="video view size: one value (square) or WIDTH HEIGHT (default 512)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    return p


def _read_transform(path: Path) -> np.ndarray:
    try:
        m = np.load(path) if path.suffix == ".npy" else np.loadtxt(path)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read a 4x4 matrix ({exc})") from None
    m = np.asarray(m, dtype=np.float64)
    if m.size != 16:
        raise ConfigError(f"{path}: a transform needs 16 numbers (4x4), found {m.size}")
    return m.reshape(4, 4)


def _check_output(path: Path, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise ExportError(f"{path}: already exists; pass --overwrite to replace it")
    parent = path.parent
    if parent and not parent.exists():
        raise ExportError(f"{path}: the folder {parent} does not exist")
    if parent and not os.access(parent, os.W_OK):
        raise ExportError(f"{path}: the folder {parent} is not writable")


def run(args: argparse.Namespace) -> int:
    # torch (through the model): imported when the command runs, so `scantalk --help` stays fast
    from scantalk.pipeline import animate

    if args.audio is None and args.text is None:
        raise ConfigError("give an AUDIO file or --text \"...\"")
    _check_output(args.output, args.overwrite)
    bar = None
    progress = None
    if not args.quiet and not args.json:
        from tqdm import tqdm

        bar = tqdm(total=0, unit="window", desc="animate", file=sys.stderr)

        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.n = done
            bar.refresh()

    try:
        anim = animate(
            args.mesh,
            args.audio,
            text=args.text,
            voice=args.voice,
            model=args.model,
            fps=args.fps,
            device=args.device,
            scale=args.scale,
            units=args.units,
            up=args.up,
            forward=args.forward,
            transform=_read_transform(args.transform) if args.transform else None,
            auto_orient=args.auto_orient,
            repair=not args.no_repair,
            max_vertices=args.max_vertices,
            window_s=args.window,
            overlap_s=args.overlap,
            progress=progress,
        )
    finally:
        if bar is not None:
            bar.close()
    options = {}
    if args.side_view:
        options["side_view"] = True
    if args.size:
        options["size"] = tuple(args.size) if len(args.size) == 2 else (args.size[0], args.size[0])
    result = anim.save(args.output, format=args.format, overwrite=args.overwrite, **options)
    out = result.path
    summary = {"file": str(out), "format": result.format, "notes": list(result.notes), **anim.report}
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        for w in anim.report.get("warnings", []):
            print(f"warning: {w}", file=sys.stderr)
        for note in result.notes:
            print(f"note: {note}", file=sys.stderr)
        t = anim.report["timings"]
        print(
            f"wrote {out}: {anim.num_frames} frames at {anim.fps:g} fps, {anim.vertices.shape[1]} vertices "
            f"({anim.duration_s:.1f} s of speech in {t['total_s']:.1f} s)"
        )
    return 0
