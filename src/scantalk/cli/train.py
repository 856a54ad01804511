"""``scantalk train CONFIG``: train a ScanTalk model (single process or ``torchrun`` DDP).

Examples::

    scantalk train configs/vocaset.toml --out runs/vocaset
    scantalk train configs/vocaset.toml --out runs/vocaset --resume          # after a crash / kill
    scantalk train configs/synthetic_whisper.toml --out runs/syn --epochs 5 --set optim.lr=3e-4
    torchrun --nproc_per_node 4 -m scantalk train configs/multi_dataset.toml --out runs/multi
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from scantalk.errors import ConfigError, ScanTalkError

__all__ = ["add_parser", "run"]

_SHORTCUTS = (
    # (option, dest, type, config key, help)
    ("--epochs", "epochs", int, "train.epochs", "number of epochs (train.epochs; the paper: 200)"),
    ("--lr", "lr", float, "optim.lr", "Adam learning rate (optim.lr; default 1e-4)"),
    ("--seed", "seed", int, "train.seed", "seed of every random generator (train.seed)"),
    ("--device", "device", str, "train.device", "auto, cpu, cuda or cuda:N (train.device)"),
    ("--num-workers", "num_workers", int, "data.num_workers", "DataLoader worker processes (data.num_workers)"),
    ("--val-every", "val_every", int, "train.val_every", "validate every N epochs, 0 = never (train.val_every)"),
    ("--save-every-steps", "save_every_steps", int, "train.save_every_steps",
     "also save the resumable checkpoint every N optimiser steps (train.save_every_steps)"),
    ("--max-steps", "max_steps", int, "train.max_steps", "stop after N optimiser steps in total (train.max_steps)"),
    ("--max-sequences", "max_sequences", int, "data.max_sequences",
     "use at most N sequences per split and dataset, for smoke tests (data.max_sequences)"),
    ("--grad-clip", "grad_clip", float, "optim.grad_clip", "max gradient norm after backward, 0 = off (optim.grad_clip)"),
    ("--frame-chunk", "frame_chunk", int, "optim.frame_chunk",
     "decode frames in chunks of N with activation checkpointing, 0 = off (optim.frame_chunk)"),
)


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``train`` and document every option."""
    p = subparsers.add_parser(
        "train",
        help="train a model from a config file",
        description=(
            "Train ScanTalk as described by a TOML or JSON config file (see configs/ and\n"
            "scantalk.train.config for every key). Checkpoints (our format: config.json +\n"
            "model.safetensors, plus the trainer state) go to OUT/checkpoints/{last,best}; logs to\n"
            "OUT/log.csv (and TensorBoard when installed). Launch under torchrun for multi-GPU /\n"
            "multi-node DDP: the same command, one process per device:\n"
            "  torchrun --nproc_per_node 4 -m scantalk train CONFIG --out DIR"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=(
            "Overrides: any config key can be set with --set SECTION.KEY=VALUE (VALUE parsed as TOML,\n"
            "e.g. --set loss.velocity=0.5 --set optim.betas=[0.9,0.99]); the shortcut options above are\n"
            "the same as --set with the key shown in parentheses. The resolved config is written to\n"
            "OUT/train_config.json."
        ),
    )
    p.add_argument("config", type=Path, help="training config file (.toml or .json)")
    p.add_argument("--out", type=Path, default=None,
                   help="run folder for checkpoints and logs (default: runs/<config file name>)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last checkpoint (model, optimiser, RNG, position in the epoch)")
    for opt, dest, tp, key, text in _SHORTCUTS:
        p.add_argument(opt, dest=dest, type=tp, default=None, metavar="N" if tp is int else "X", help=text)
    p.add_argument("--frozen-encoder", action=argparse.BooleanOptionalAction, default=None,
                   help="freeze the audio encoder and precompute its features once (train.frozen_encoder)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set loss.lip=1.0 (repeatable)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (train.progress = false)")
    p.add_argument("--json", action="store_true", help="print the run summary as JSON on stdout at the end")
    p.add_argument("--quiet", action="store_true", help="only warnings and errors on the terminal")
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="torch/BLAS threads of each training process (default: $SCANTALK_THREADS, else the free "
                        "cores = usable cores minus the load average, at least 1; under torchrun: the usable "
                        "cores divided by the processes)")
    return p


def _overrides(args: argparse.Namespace) -> list[str]:
    out = list(args.overrides)
    for _opt, dest, tp, key, _text in _SHORTCUTS:
        value = getattr(args, dest)
        if value is not None:
            text = json.dumps(value) if tp is str else repr(value)
            out.append(f"{key}={text}")
    if args.frozen_encoder is not None:
        out.append(f"train.frozen_encoder={'true' if args.frozen_encoder else 'false'}")
    if args.no_progress:
        out.append("train.progress=false")
    return out


def run(args: argparse.Namespace) -> int:
    """Run the training; returns 0 on success."""
    import os

    from scantalk.runtime import apply_threads, available_cores
    from scantalk.train.config import load_config
    from scantalk.train.trainer import train

    requested = args.threads
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if requested is None and not os.environ.get("SCANTALK_THREADS", "").strip() and world > 1:
        requested = max(1, available_cores() // world)  # torchrun: share the cores between the processes
    plan = apply_threads(requested)
    logging.getLogger(__name__).info("threads: %d (%s)", plan.threads, plan.source)
    if args.quiet:
        logging.getLogger().setLevel(logging.WARNING)
    cfg = load_config(args.config, _overrides(args))
    out = args.out if args.out is not None else Path("runs") / args.config.stem
    if args.resume and not out.exists():
        raise ConfigError(f"--resume: the run folder {out} does not exist")
    result = train(cfg, out, resume=args.resume)
    summary = {
        "out": str(result.out_dir),
        "epoch": result.epoch,
        "step": result.step,
        "best_metric": result.best_metric,
        "best_metric_name": result.best_metric_name,
        "last_checkpoint": str(result.last_checkpoint) if result.last_checkpoint else None,
        "best_checkpoint": str(result.best_checkpoint) if result.best_checkpoint else None,
        "skipped": result.skipped,
    }
    if int(os.environ.get("RANK", "0")) == 0:
        if args.json:
            print(json.dumps(summary, indent=1))
        else:
            print(f"trained {result.epoch} epoch(s), {result.step} step(s); last checkpoint: {summary['last_checkpoint']}")
            if result.best_checkpoint:
                print(f"best checkpoint ({result.best_metric_name} {result.best_metric:.6g}): {result.best_checkpoint}")
            if result.skipped:
                print(f"{len(result.skipped)} sequence(s) skipped:")
                for s in result.skipped:
                    print(f"  {s}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m scantalk.cli.train CONFIG ...``: the ``train`` command alone (same options)."""
    import sys

    parser = argparse.ArgumentParser(prog="scantalk")
    sub = parser.add_subparsers(dest="command")
    add_parser(sub)
    args = parser.parse_args(["train", *(sys.argv[1:] if argv is None else argv)])
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        return run(args)
    except ScanTalkError as exc:
        print(f"scantalk train: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
