"""`scantalk synth --out DIR --sequences N --seed S`: write a procedural talking-face dataset."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "synth",
        help="write a procedural speech-synchronised face dataset (generic layout) with exact ground truth",
        description=(
            "Generate talking-face sequences: espeak-ng speech with phoneme timings, coarticulated articulation "
            "(jaw, lip closure, rounding, spreading, f/v tuck) and a rig that moves any face mesh; written in the "
            "scantalk generic layout (dataset.json, meshes/, sequences/<seq>/{meta.json, vertices.npy, audio.wav}). "
            "Identities: the real neutral faces of ../shared (vocaset, biwi6, multiface; published subject splits), "
            "procedural heads (always available) and the ARKit mesh with its 52 blendshapes. The test split is a "
            "benchmark with held-out voices, sentences, identities and (test_unseen_topology) unseen topologies. "
            "The same seed gives byte-identical vertices.npy. This is procedural motion, not captured motion: "
            "see docs/synthetic.md."
        ),
    )
    p.add_argument("--out", type=Path, required=True, help="output dataset folder")
    p.add_argument("--sequences", type=int, default=40, help="number of espeak-ng sequences (default 40)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--fps", type=float, default=30.0, help="frames per second (default 30)")
    p.add_argument("--identities", default="vocaset,biwi6,multiface,procedural,arkit",
                   help="comma-separated identity families (default: all; missing ones are skipped)")
    p.add_argument("--shared-dir", type=Path, default=None,
                   help="the shared data folder with data/meshes (default: $SCANTALK_SHARED or ../shared)")
    p.add_argument("--procedural", type=int, default=12, help="number of procedural heads (default 12)")
    p.add_argument("--split", choices=("benchmark", "none"), default="benchmark",
                   help="benchmark: add the unseen-topology test identities (default); none: only the identities")
    p.add_argument("--real-audio", type=Path, default=None,
                   help="folder with real recordings and alignments/<clip>.tsv (word, ARPAbet phone, start_s, end_s)")
    p.add_argument("--head-motion", type=float, default=0.0, metavar="DEG",
                   help="amplitude in degrees of a small smooth rigid head motion (default 0: the head stays still)")
    p.add_argument("--neural-voice-share", type=float, default=0.0, metavar="P",
                   help="share of the training sequences spoken by the neural voice (Piper 'joe', phones by forced "
                        "alignment; needs the 'voices' extra) instead of espeak-ng (default 0)")
    p.add_argument("--name", default="scantalk-synth", help="dataset name in dataset.json")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    return p


def run(args: argparse.Namespace) -> int:
    from scantalk.data.synthetic.generate import SynthConfig, write_dataset

    fams = tuple(s.strip() for s in str(args.identities).split(",") if s.strip())
    cfg = SynthConfig(out=args.out, sequences=args.sequences, seed=args.seed, fps=args.fps, identities=fams,
                      shared_dir=args.shared_dir, procedural_count=args.procedural,
                      unseen_topologies=args.split == "benchmark", real_audio=args.real_audio, name=args.name,
                      head_motion=args.head_motion, neural_voice_share=args.neural_voice_share,
                      progress=not args.quiet)
    summary = write_dataset(cfg)
    counts = {k: len(v) for k, v in summary["splits"].items()}
    if args.json:
        json.dump({"out": str(args.out), "splits": counts, "identities": len(summary["identities"])}, sys.stdout,
                  indent=2)
        sys.stdout.write("\n")
    else:
        print(f"wrote {sum(counts[s] for s in ('train', 'val', 'test'))} sequences to {args.out} "
              f"({', '.join(f'{k}: {v}' for k, v in counts.items())}; {len(summary['identities'])} identities)")
    return 0
