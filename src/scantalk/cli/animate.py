"""`scantalk animate MESH [AUDIO] -o OUT`: any face mesh + speech -> an animation file."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from scantalk.constants import ENGINES, WINDOW_BLENDS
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
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="torch/BLAS threads (default: the free cores = usable cores minus the load average, "
                        "so shared cores are never oversubscribed; also $SCANTALK_THREADS)")
    p.add_argument("--batch", type=Path, default=None, metavar="DIR_OR_LIST",
                   help="animate every audio file in this folder (or listed one per line in this text file) "
                        "with the model and mesh loaded once; -o is then an output folder and --format the "
                        "files' format (default npz)")
    add_alignment_arguments(p)
    a = p.add_argument_group("audio windows")
    a.add_argument("--window", type=float, default=20.0, help="audio window in seconds (default 20)")
    a.add_argument("--overlap", type=float, default=1.0, help="cross-faded overlap in seconds (default 1)")
    a.add_argument("--engine", choices=ENGINES, default="auto",
                   help="inference engine: numpy (no torch import: seconds faster to start; the default model on "
                        "the CPU), torch (every model, GPUs), auto (numpy for the default model on jobs of up to "
                        "3 million vertices x frames, torch beyond; default)")
    a.add_argument("--encoder-window", type=float, default=None, metavar="S",
                   help="padded window of the audio encoder in seconds (default: its own, 30 s for Whisper); "
                        "shorter is faster on short clips and changes the output slightly")
    a.add_argument("--context", type=float, default=0.0, metavar="S",
                   help="seconds of past audio each window's audio encoder also sees (default 0)")
    a.add_argument("--blend", choices=WINDOW_BLENDS, default="latent",
                   help="cross-fade the windows' audio latents and decode each frame once (latent, default) or "
                        "cross-fade the decoded windows (output)")
    v = p.add_argument_group("video (.mp4)")
    v.add_argument("--side-view", action="store_true", help="render a side view beside the front view")
    v.add_argument("--size", type=int, nargs="+", default=None, metavar="PX",
                   help="video view size: one value (square) or WIDTH HEIGHT (default 512)")
    p.add_argument("--solve-blendshapes", action="store_true",
                   help="MESH is a rig (.glb/.gltf with named morph targets): animate its neutral and write "
                        "per-frame shape weights to -o (.csv in the ARKit / Live Link Face layout for "
                        "ARKit-named shapes, .json otherwise)")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    return p


def add_alignment_arguments(p: argparse.ArgumentParser) -> None:
    """The options that put a mesh into the model frame (shared by ``animate`` and ``stream``)."""
    g = p.add_argument_group("putting the mesh into the model frame (metres, y up, +z front)")
    g.add_argument("--scale", type=float, default=None, help="factor from the mesh's units to metres")
    g.add_argument("--units", choices=["m", "cm", "mm"], default=None, help="the mesh's units (default: guessed)")
    g.add_argument("--up", default=None, help="the mesh's up axis, e.g. +z (default +y)")
    g.add_argument("--forward", default=None, help="the axis the face looks along, e.g. -y (default +z)")
    g.add_argument("--transform", type=Path, default=None, help="text or .npy file with a 4x4 mesh-to-model matrix")
    g.add_argument("--landmarks", type=Path, default=None,
                   help="text or .npy file: 68 (iBUG) or 51 (FLAME) landmarks as vertex ids or x y z rows")
    g.add_argument("--auto-orient", action=argparse.BooleanOptionalAction, default=True,
                   help="fit the pose from the geometry (default); --no-auto-orient keeps the axes as given")
    g.add_argument("--no-repair", action="store_true", help="skip scan repair (not recommended for scans)")
    g.add_argument("--max-vertices", type=int, default=250_000, help="refuse larger meshes (default 250000)")
    g.add_argument("--mouth-cut", action=argparse.BooleanOptionalAction, default=True,
                   help="cut a closed mouth open along the lip contact line for the model (default; the output "
                        "keeps your mesh's vertices and faces); --no-mouth-cut feeds the mesh as it is")


def alignment_options(args: argparse.Namespace) -> dict:
    """:func:`scantalk.pipeline.prepare_face` keywords from :func:`add_alignment_arguments`' options."""
    return dict(
        scale=args.scale, units=args.units, up=args.up, forward=args.forward,
        transform=_read_transform(args.transform) if args.transform else None, auto_orient=args.auto_orient,
        landmarks=_read_landmarks(args.landmarks) if args.landmarks else None,
        repair=not args.no_repair, max_vertices=args.max_vertices, mouth_cut=args.mouth_cut,
    )


def _read_transform(path: Path) -> np.ndarray:
    try:
        m = np.load(path) if path.suffix == ".npy" else np.loadtxt(path)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read a 4x4 matrix ({exc})") from None
    m = np.asarray(m, dtype=np.float64)
    if m.size != 16:
        raise ConfigError(f"{path}: a transform needs 16 numbers (4x4), found {m.size}")
    return m.reshape(4, 4)


def _read_landmarks(path: Path) -> np.ndarray:
    try:
        lm = np.load(path, allow_pickle=False) if path.suffix == ".npy" else np.loadtxt(path, delimiter=None)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read landmarks ({exc})") from None
    lm = np.asarray(lm, dtype=np.float64)
    if lm.ndim == 2 and lm.shape[1] == 1:
        lm = lm[:, 0]
    if not (lm.ndim == 1 or (lm.ndim == 2 and lm.shape[1] == 3)) or len(lm) not in (51, 68):
        raise ConfigError(f"{path}: landmarks must be 68 or 51 vertex ids or x y z rows, got shape {lm.shape}")
    return lm.astype(np.int64) if lm.ndim == 1 else lm


def _check_output(path: Path, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise ExportError(f"{path}: already exists; pass --overwrite to replace it")
    parent = path.parent
    if parent and not parent.exists():
        raise ExportError(f"{path}: the folder {parent} does not exist")
    if parent and not os.access(parent, os.W_OK):
        raise ExportError(f"{path}: the folder {parent} is not writable")


def _save_options(args: argparse.Namespace) -> dict:
    options: dict = {}
    if args.side_view:
        options["side_view"] = True
    if args.size:
        options["size"] = tuple(args.size) if len(args.size) == 2 else (args.size[0], args.size[0])
    return options


def _run_batch(args: argparse.Namespace) -> int:
    from scantalk.batch import animate_batch, audio_files

    if args.audio is not None or args.text is not None:
        raise ConfigError("--batch takes the audio from DIR_OR_LIST: give no AUDIO or --text")
    if not args.output.is_dir():
        raise ExportError(f"{args.output}: with --batch, -o must be an existing folder")
    files = audio_files(args.batch)
    done = 0

    def report(path: Path, anim) -> None:
        nonlocal done
        done += 1
        if not args.quiet and not args.json:
            print(f"[{done}/{len(files)}] wrote {path}: {anim.num_frames} frames "
                  f"({anim.duration_s:.1f} s of speech in {anim.report['timings']['total_s']:.1f} s)", file=sys.stderr)

    result = animate_batch(
        args.mesh, files, args.output, format=args.format or "npz", overwrite=args.overwrite, model=args.model,
        device=args.device, threads=args.threads, save_options=_save_options(args), on_done=report,
        fps=args.fps, window_s=args.window, overlap_s=args.overlap, encoder_window_s=args.encoder_window,
        context_s=args.context, blend=args.blend, **alignment_options(args),
    )
    summary = {"written": [str(p) for p in result.written], "failed": result.failed, "audio_s": result.audio_s,
               "wall_s": result.wall_s, "setup_s": result.setup_s}
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        for clip, err in result.failed.items():
            print(f"error: {clip}: {err}", file=sys.stderr)
        print(f"wrote {len(result.written)} of {len(files)} animations to {args.output} "
              f"({result.audio_s:.1f} s of speech in {result.wall_s:.1f} s)")
    return 1 if result.failed else 0


def run(args: argparse.Namespace) -> int:
    from scantalk.pipeline import animate

    if args.batch is not None:
        return _run_batch(args)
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

    rig = None
    mesh_input = args.mesh
    if args.solve_blendshapes:
        from scantalk.export.blendshapes import read_gltf_rig
        from scantalk.geometry.mesh import Mesh

        if args.output.suffix.lower() not in (".csv", ".json"):
            raise ExportError(f"{args.output}: --solve-blendshapes writes .csv (ARKit) or .json weights")
        rig = read_gltf_rig(args.mesh)
        mesh_input = Mesh(rig.neutral, rig.faces, source=args.mesh)
    try:
        anim = animate(
            mesh_input,
            args.audio,
            text=args.text,
            voice=args.voice,
            model=args.model,
            fps=args.fps,
            device=args.device,
            **alignment_options(args),
            window_s=args.window,
            overlap_s=args.overlap,
            encoder_window_s=args.encoder_window,
            context_s=args.context,
            blend=args.blend,
            engine=args.engine,
            progress=progress,
            threads=args.threads,
        )
    finally:
        if bar is not None:
            bar.close()
    if rig is not None:
        return _write_rig_weights(args, anim, rig)
    options = _save_options(args)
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


def _write_rig_weights(args: argparse.Namespace, anim, rig) -> int:
    """--solve-blendshapes: solve the rig's weights for the animation and write them."""
    from scantalk.export.blendshapes import mouth_vertex_weights, solve_blendshapes, write_blendshape_weights

    # glTF rigs are y up, looking +z: the lip region can be found on the neutral as it is
    solve = solve_blendshapes(anim.vertices, rig, anim.fps,
                              vertex_weights=mouth_vertex_weights(rig.neutral, rig.faces))
    result = write_blendshape_weights(args.output, solve, overwrite=args.overwrite)
    summary = {"file": str(result.path), "format": result.format, "shapes": list(solve.names),
               "frames": int(solve.weights.shape[0]), "fps": solve.fps, "rms_error": solve.rms_error,
               "motion_rms": solve.motion_rms, "relative_error": solve.relative_error}
    if args.json:
        print(json.dumps({**summary, **anim.report}, indent=2, default=str))
    else:
        print(f"wrote {result.path}: {len(solve.names)} shape weights x {solve.weights.shape[0]} frames at "
              f"{solve.fps:g} fps (re-synthesis error {100 * solve.relative_error:.1f} % of the motion's RMS)")
    return 0
