"""Compare training runs epoch by epoch from their ``log.csv`` (written by ``scantalk train``).

    python scripts/compare_training_runs.py NAME=RUN_DIR [NAME=RUN_DIR ...] --json OUT.json [--note TEXT]

For each run: per epoch the training loss and MSE (means over the epoch) and the validation loss,
LVE and MVE (the trainer's validation split); then the best validation loss and its epoch, the last
epoch's training loss, and the gap between the two (training below validation = the model fits its
training data better than it generalises). The table printed and the JSON hold the same numbers.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

TRAIN_KEYS = ("train_loss", "train_mse")
VAL_KEYS = ("val_loss", "lve", "mve")


def read_run(run: Path) -> dict:
    """Per-epoch training and validation scores of one run (``run/log.csv``) and its config."""
    epochs: dict[int, dict[str, float]] = {}
    with (run / "log.csv").open() as fh:
        for row in csv.DictReader(fh):
            if (row["split"] == "train_epoch" and row["key"] in TRAIN_KEYS) or (
                    row["split"] == "val" and row["key"] in VAL_KEYS):
                e = epochs.setdefault(int(row["epoch"]), {"step": int(row["step"])})
                e[row["key"]] = float(row["value"])
    rows = [{"epoch": k, **v} for k, v in sorted(epochs.items()) if all(x in v for x in TRAIN_KEYS + VAL_KEYS)]
    if not rows:
        raise SystemExit(f"{run / 'log.csv'}: no validated epoch")
    best = min(rows, key=lambda r: r["val_loss"])
    cfg = json.loads((run / "train_config.json").read_text()) if (run / "train_config.json").exists() else {}
    return {"epochs": rows, "best_epoch": best["epoch"], "best_val_loss": best["val_loss"],
            "best_lve": best["lve"], "best_mve": best["mve"], "last_train_loss": rows[-1]["train_loss"],
            "last_train_mse": rows[-1]["train_mse"], "model": cfg.get("model", {}), "optim": cfg.get("optim", {})}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="NAME=RUN_DIR (the folder holding log.csv)")
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--note", default="", help="what the runs are, stored with the numbers")
    a = ap.parse_args()
    out = {"note": a.note, "runs": {}}
    for spec in a.runs:
        name, _, path = spec.partition("=")
        out["runs"][name] = read_run(Path(path))
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(out, indent=1) + "\n")
    print("| run | epochs | best val loss (epoch) | val LVE mm^2 | val MVE mm | last train loss | last train / best val |")
    print("|---|---|---|---|---|---|---|")
    for name, r in out["runs"].items():
        print(f"| {name} | {len(r['epochs'])} | {r['best_val_loss']:.4g} ({r['best_epoch']}) | {r['best_lve'] * 1e6:.2f} | "
              f"{r['best_mve'] * 1e3:.3f} | {r['last_train_loss']:.4g} | {r['last_train_loss'] / r['best_val_loss']:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
