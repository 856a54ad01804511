"""The run log: ``OUT/log.csv`` in long format (one row per logged number) and TensorBoard events.

Only rank 0 writes. On resume the rows written after the checkpoint are dropped (they will be
redone); a run that crashed before its first checkpoint starts a fresh log (the old one is kept
as ``log.csv.prev``).
"""

from __future__ import annotations

import csv
import os
import time
from pathlib import Path
from typing import Any

from scantalk.atomic import atomic_path

FIELDS = ["time", "epoch", "step", "split", "dataset", "sequence", "key", "value"]


class RunLog:
    """Appends rows to ``path`` (CSV) and, when opened, to a TensorBoard writer.

    Args:
        path: the CSV file.
        enabled: False on ranks other than 0 (every method is then a no-op).
    """

    def __init__(self, path: Path, *, enabled: bool = True) -> None:
        self.path = Path(path)
        self.enabled = enabled
        self._tb: Any = None

    def start(self, *, resumed: bool, epoch: int, step: int, tensorboard_dir: Path | None) -> None:
        """Prepare the log for a run: truncate it to the checkpoint on resume, else start afresh."""
        if not self.enabled:
            return
        if resumed:
            self.truncate(epoch=epoch, step=step)
        elif self.path.exists():  # a run that crashed before its first checkpoint: start afresh
            os.replace(self.path, self.path.with_suffix(".csv.prev"))
        if tensorboard_dir is not None:
            try:
                from torch.utils.tensorboard import (
                    SummaryWriter,  # optional: needs the tensorboard package
                )
            except ImportError:
                return
            self._tb = SummaryWriter(str(tensorboard_dir))

    @staticmethod
    def rows(split: str, values: dict[str, float], *, epoch: int, step: int, dataset: str = "",
             sequence: str = "") -> list[dict[str, Any]]:
        """One row per ``values`` entry, stamped with the time, epoch and step."""
        now = f"{time.time():.3f}"
        return [
            {"time": now, "epoch": epoch, "step": step, "split": split, "dataset": dataset,
             "sequence": sequence, "key": k, "value": repr(float(v))}
            for k, v in values.items()
        ]

    def write(self, rows: list[dict[str, Any]]) -> None:
        """Append ``rows`` to the CSV (header on a new file) and to TensorBoard."""
        if not self.enabled or not rows:
            return
        new = not self.path.exists()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=FIELDS)
            if new:
                w.writeheader()
            w.writerows(rows)
        if self._tb is not None:
            for r in rows:
                tag = f"{r['split']}/{r['key']}" if not r["dataset"] else f"{r['split']}/{r['dataset']}/{r['key']}"
                self._tb.add_scalar(tag, float(r["value"]), int(r["step"]))

    def truncate(self, *, epoch: int, step: int) -> None:
        """Drop rows written after the checkpoint at ``epoch`` / ``step`` (atomic rewrite)."""
        if not self.enabled or not self.path.exists():
            return
        with self.path.open("r", newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))

        def keep_row(r: dict[str, str]) -> bool:
            if int(r["step"]) > step:
                return False
            return r["split"] == "train" or int(r["epoch"]) <= epoch

        keep = [r for r in rows if keep_row(r)]
        if len(keep) == len(rows):
            return
        with atomic_path(self.path, suffix=".csv") as tmp:
            with tmp.open("w", newline="", encoding="utf-8") as fh:
                w = csv.DictWriter(fh, fieldnames=FIELDS)
                w.writeheader()
                w.writerows(keep)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
            self._tb = None
