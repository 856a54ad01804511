"""``scantalk evaluate``: LVE / MVE / FDD of predictions (or of a model) on a dataset split.

Examples::

    scantalk evaluate --predictions preds/ --data VOCASET/ --faces-mesh FLAME_sample.ply \\
        --lip-mask FLAME_lips_idx.mat --upper-mask upper_mask.npy --json report.json --csv per_seq.csv
    scantalk evaluate --model runs/vocaset/checkpoints/best --data VOCASET/ --faces-mesh FLAME_sample.ply \\
        --save-predictions preds/
    scantalk evaluate --predictions preds/ --data my_captures/ --split test     # generic layout, derived masks
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from scantalk.errors import DataError

__all__ = ["add_parser", "run"]

log = logging.getLogger(__name__)


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``evaluate`` and document every option."""
    from scantalk.data.datasets import DATASET_FORMATS

    p = subparsers.add_parser(
        "evaluate",
        help="LVE / MVE / FDD of predictions or of a model on a dataset split",
        description=(
            "Score predictions with the field's metrics, computed as ScanTalk / FaceFormer's code does "
            "(LVE: mean over frames of the max SQUARED lip-vertex error; MVE: mean L2 error over all vertices "
            "and frames; FDD: upper-face dynamics deviation, ground truth minus prediction, signed), in float64, "
            "each prediction truncated to the ground truth's length. Ground truth comes from the dataset at the "
            "fps the model predicts (VOCAset: 60 fps stored, every 2nd frame used). The report gives the values "
            "in data units (m, m^2), in mm / mm^2, at the paper-table scales, and names the mask files used; "
            "for a topology without mask files the lip and upper-face regions are derived automatically and "
            "the report says so."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("Examples::", 1)[1],
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--predictions", metavar="DIR", type=Path,
                     help="folder of predictions DIR/<sequence name>.npy, each (T, V, 3) or (T, 3V) float, metres, "
                          "same vertex order as the dataset's neutral mesh")
    src.add_argument("--model", metavar="CKPT", type=Path,
                     help="a checkpoint (our directory: config.json + model.safetensors, or a published .pth.tar) "
                          "to run on every sequence of the split instead of reading predictions")
    p.add_argument("--data", metavar="DATASET_ROOT", type=Path, required=True, help="the dataset folder")
    p.add_argument("--format", choices=sorted(DATASET_FORMATS), default=None,
                   help="dataset layout (default: detected from the files): vocaset = FaceFormer layout "
                        "(vertices_npy/, wav/, templates.pkl), vocaset-official (data_verts.npy ...), biwi6, "
                        "multiface, generic (dataset.json)")
    p.add_argument("--faces-mesh", metavar="FILE", type=Path, default=None,
                   help="VOCAset only: the FLAME mesh giving the faces (FLAME_sample.ply); default: searched in "
                        "the dataset folder")
    p.add_argument("--split", default="test",
                   help="which split to score: train, val, test (default) or all (every sequence)")
    p.add_argument("--protocol", default=None,
                   help="split protocol: scantalk (by subject, default for the published datasets), faceformer / "
                        "codetalker (subjects and sentence ranges), dataset (the splits in a generic "
                        "dataset.json, its default), or a split JSON file")
    p.add_argument("--lip-mask", metavar="FILE", type=Path, default=None,
                   help="lip vertex ids for LVE: .mat (1-based, e.g. FLAME_lips_idx.mat), .npy / .txt (0-based, "
                        "e.g. mouth_indices.npy, BIWI lve.txt) or .pkl; default: the published file in the dataset "
                        "folder, else derived from the neutral mesh")
    p.add_argument("--upper-mask", metavar="FILE", type=Path, default=None,
                   help="upper-face vertex ids for FDD (e.g. upper_mask.npy, upper_indices.npy, BIWI fdd.txt); "
                        "same rules as --lip-mask")
    p.add_argument("--json", metavar="OUT", type=Path, default=None,
                   help="write the full report (metrics, masks, per-sequence values, skipped sequences) as JSON")
    p.add_argument("--csv", metavar="OUT", type=Path, default=None, help="write one CSV row per sequence")
    p.add_argument("--save-predictions", metavar="DIR", type=Path, default=None,
                   help="save every prediction as DIR/<sequence name>.npy (T, V, 3) float32, for later evaluation")
    p.add_argument("--allow-missing", action="store_true",
                   help="skip (and report) sequences with no prediction or bad data instead of stopping")
    p.add_argument("--check", choices=("quick", "full"), default="quick",
                   help="dataset check at start-up: quick (headers) or full (read every frame and clip)")
    p.add_argument("--device", default="cpu", help="torch device for --model (cpu, cuda, cuda:N; default cpu)")
    p.add_argument("--quiet", action="store_true", help="print nothing but errors (use with --json / --csv)")
    p.add_argument("--print-json", action="store_true", help="print the JSON report on stdout instead of the table")
    return p


def run(args: argparse.Namespace) -> int:
    from scantalk.data.datasets import open_dataset
    from scantalk.data.splits import select_split
    from scantalk.evaluate.report import format_table, write_csv, write_json
    from scantalk.evaluate.runner import PredictionFolder, evaluate_dataset, model_predictor

    kwargs = {}
    if args.faces_mesh is not None:
        kwargs["faces_mesh"] = args.faces_mesh
    ds = open_dataset(args.data, args.format, check=args.check, **kwargs)
    if args.split == "all":
        data, protocol = ds, "all"
    else:
        data = select_split(ds, args.split, args.protocol)
        protocol = args.protocol or ("dataset" if ds.format == "generic" else "scantalk")
    if args.predictions is not None:
        predictor = PredictionFolder(args.predictions)
        if not any(args.predictions.rglob("*.npy")):
            raise DataError(f"{args.predictions}: the predictions folder holds no .npy files")
    else:
        predictor = model_predictor(args.model, args.device)

    def progress(i: int, n: int, name: str) -> None:
        if not args.quiet and sys.stderr.isatty():
            print(f"\r[{i}/{n}] {name[:60]:<60}", end="", file=sys.stderr, flush=True)

    report = evaluate_dataset(
        data,
        predictor,
        lip_mask=args.lip_mask,
        upper_mask=args.upper_mask,
        allow_missing=args.allow_missing,
        save_predictions=args.save_predictions,
        split=args.split,
        protocol=str(protocol),
        progress=progress,
    )
    if not args.quiet and sys.stderr.isatty():
        print(file=sys.stderr)
    report["source"] = str(args.predictions if args.predictions is not None else args.model)
    if args.json is not None:
        write_json(args.json, report)
    if args.csv is not None:
        write_csv(args.csv, report["sequences"])
    if args.print_json:
        print(json.dumps({k: v for k, v in report.items() if k != "lve_per_frame"}, indent=2, default=str))
    elif not args.quiet:
        print(format_table(report))
        for what, path in (("JSON report", args.json), ("per-sequence CSV", args.csv),
                           ("predictions", args.save_predictions)):
            if path is not None:
                print(f"{what}: {path}")
    return 0
