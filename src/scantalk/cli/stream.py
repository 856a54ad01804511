"""`scantalk stream MESH [AUDIO | - | --mic] -o OUT.npz`: live speech in, animation frames out.

Frames leave as soon as they are final (every frame has seen ``--lookahead`` seconds of future
audio): ``--raw-out PATH`` (or ``-`` for stdout) receives each frame as V x 3 little-endian float32
in the mesh's frame, units and vertex order; ``-o`` writes the whole animation when the stream ends.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from scantalk.cli.animate import (
    _check_output,
    add_alignment_arguments,
    alignment_options,
)
from scantalk.constants import (
    STREAM_BLEND,
    STREAM_CONTEXT_S,
    STREAM_ENCODER_WINDOW_S,
    STREAM_LOOKAHEAD_S,
    STREAM_WINDOW_S,
    WINDOW_BLENDS,
)
from scantalk.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "stream",
        help="animate a face from live speech (a file in real time, raw PCM on stdin, or a microphone)",
        description=(
            "Animate a face mesh from speech that arrives while it plays: an audio file read at real-time pace, "
            "raw PCM on stdin (AUDIO = '-', with --rate/--channels/--pcm declaring it), or the default microphone "
            "(--mic, needs the sounddevice package). The model looks --lookahead seconds into the future; frames "
            "leave with that look-ahead plus the hop (window - look-ahead), one frame and the compute (printed at the "
            "end). The output equals `scantalk animate --window W --overlap LOOKAHEAD --encoder-window E --context C "
            "--blend B` on the same audio."
        ),
    )
    p.add_argument("mesh", type=Path, help="face mesh: OBJ, PLY, OFF or STL")
    p.add_argument("audio", nargs="?", default=None, help="audio file, or '-' for raw PCM on stdin")
    p.add_argument("--mic", action="store_true", help="record from the default microphone (Ctrl-C ends the stream)")
    p.add_argument("-o", "--output", type=Path, default=None, help="write the whole animation here at the end")
    p.add_argument("--raw-out", default=None, metavar="PATH",
                   help="write each final frame as V*3 float32 (little-endian) to PATH, or '-' for stdout")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.add_argument("--model", default=None, help="checkpoint (default: the embedded model)")
    p.add_argument("--fps", type=float, default=30.0, help="output frame rate (default 30)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--threads", type=int, default=None, metavar="N", help="torch/BLAS threads (default: automatic)")
    w = p.add_argument_group("windows")
    w.add_argument("--window", type=float, default=STREAM_WINDOW_S,
                   help=f"window in seconds (default {STREAM_WINDOW_S:g}); the hop is window - look-ahead")
    w.add_argument("--lookahead", type=float, default=STREAM_LOOKAHEAD_S,
                   help="future audio every frame sees = the windows' overlap, shorter than the window "
                        f"(default {STREAM_LOOKAHEAD_S:g})")
    w.add_argument("--context", type=float, default=STREAM_CONTEXT_S, metavar="S",
                   help=f"past audio each window's encoder also sees, in seconds (default {STREAM_CONTEXT_S:g})")
    w.add_argument("--blend", choices=WINDOW_BLENDS, default=STREAM_BLEND,
                   help="cross-fade the audio latents and decode each frame once (latent, default) or cross-fade "
                        "the decoded windows (output)")
    w.add_argument("--encoder-window", type=float, default=STREAM_ENCODER_WINDOW_S, metavar="S",
                   help="padded window of the audio encoder in seconds, at least window + context (Whisper's own: "
                        f"30; default {STREAM_ENCODER_WINDOW_S:g}: much faster per window, a slightly different output)")
    i = p.add_argument_group("input")
    i.add_argument("--rate", type=int, default=16000, help="stdin PCM / microphone sample rate in Hz (default 16000)")
    i.add_argument("--channels", type=int, default=1, help="stdin PCM / microphone channels (default 1)")
    i.add_argument("--pcm", choices=["s16le", "f32le"], default="s16le", help="stdin sample format (default s16le)")
    i.add_argument("--chunk", type=float, default=0.02,
                   help="chunk length in seconds (default 0.02: an audio callback's usual size; a frame cannot leave before the chunk that completes its window)")
    i.add_argument("--stall-timeout", type=float, default=5.0,
                   help="seconds without audio after which stdin/microphone input is an error (default 5)")
    i.add_argument("--no-realtime", action="store_true", help="read an AUDIO file as fast as possible")
    add_alignment_arguments(p)
    p.add_argument("--json", action="store_true", help="print a JSON summary (latency, frames) on stdout")
    return p


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from scantalk.stream import FaceStream, file_chunks, microphone_chunks, pcm_chunks

    sources = (args.audio is not None) + bool(args.mic)
    if sources != 1:
        raise ConfigError("give exactly one audio source: a file, '-' (raw PCM on stdin) or --mic")
    if args.output is None and args.raw_out is None:
        raise ConfigError("give -o OUT (the whole animation) and/or --raw-out PATH|- (frames as they leave)")
    if args.output is not None:
        _check_output(args.output, args.overwrite)
    if args.raw_out == "-" and args.json:
        raise ConfigError("--raw-out - and --json both write to stdout: choose one")
    if args.mic:
        rate, channels = args.rate, args.channels
        chunks = microphone_chunks(sample_rate=rate, channels=channels, chunk_s=args.chunk,
                                   stall_timeout_s=args.stall_timeout)
    elif args.audio == "-":
        rate, channels = args.rate, args.channels
        chunks = pcm_chunks(sys.stdin.buffer, channels=channels, dtype=args.pcm, chunk_s=args.chunk,
                            sample_rate=rate, stall_timeout_s=args.stall_timeout)
    else:
        rate, channels, chunks = file_chunks(args.audio, chunk_s=args.chunk, realtime=not args.no_realtime)
    raw = None
    if args.raw_out == "-":
        raw = sys.stdout.buffer
    elif args.raw_out is not None:
        raw = open(args.raw_out, "wb")  # noqa: SIM115 - closed below

    def emit(first: int, vertices: np.ndarray) -> None:
        if raw is not None:
            raw.write(vertices.astype("<f4").tobytes())
            raw.flush()

    stream = FaceStream(
        args.mesh, args.model, fps=args.fps, window_s=args.window, lookahead_s=args.lookahead,
        encoder_window_s=args.encoder_window, context_s=args.context, blend=args.blend, sample_rate=rate,
        channels=channels, device=args.device, threads=args.threads, on_frames=emit, keep=args.output is not None,
        **alignment_options(args),
    )
    try:
        try:
            for chunk in chunks:
                if isinstance(chunk, tuple):  # a file: (block, due time on the real-time clock)
                    stream.feed(chunk[0], arrival_time=chunk[1])
                else:
                    stream.feed(chunk)
        except KeyboardInterrupt:
            pass  # Ctrl-C ends a microphone stream: flush what arrived
        finally:
            stream.close()  # flushes the last frames even when the input failed
    finally:
        if raw is not None and raw is not sys.stdout.buffer:
            raw.close()
    lat = stream.stats.latencies()
    summary = {
        "frames": int(lat.shape[0]), "fps": args.fps, "window_s": args.window, "lookahead_s": args.lookahead,
        "encoder_window_s": args.encoder_window, "context_s": args.context, "blend": args.blend,
        "latency_s": {"mean": float(lat.mean()), "p95": float(np.percentile(lat, 95)), "max": float(lat.max()),
                      # sustained real time: the latency of the last 10 s is no larger than that of the first 10 s
                      "first_10s_mean": float(lat[: int(10 * args.fps)].mean()),
                      "last_10s_mean": float(lat[-int(10 * args.fps):].mean())},
        "compute_s": stream.stats.compute_s, "windows": stream.stats.windows, "threads": stream.plan.threads,
        "frame_workers": stream.plan.frame_workers,
    }
    if args.output is not None:
        from scantalk.animation import Animation
        from scantalk.constants import SAMPLE_RATE

        anim = Animation(vertices=stream.vertices(), faces=stream.face.user_mesh.faces, fps=float(args.fps),
                         audio=stream.audio(), audio_path=None, sample_rate=SAMPLE_RATE, report={"stream": summary})
        summary["file"] = str(anim.save(args.output, overwrite=args.overwrite).path)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"streamed {summary['frames']} frames at {args.fps:g} fps; latency mean {summary['latency_s']['mean']:.2f} s, "
              f"max {summary['latency_s']['max']:.2f} s (look-ahead {args.lookahead:g} s)", file=sys.stderr)
    return 0
