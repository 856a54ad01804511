"""Evaluation reports: a terminal table, a JSON file and a per-sequence CSV (atomic writes).

Every report names the mask files (or says the regions were derived) next to the numbers, since the
field's lip and upper-face masks differ between papers.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from scantalk.atomic import atomic_save_npy, atomic_write_text

__all__ = ["format_table", "write_json", "write_csv", "atomic_write_text", "save_array"]

CSV_COLUMNS = (
    "name", "dataset", "subject", "topology", "frames", "pred_frames", "gt_frames",
    "lve", "mve", "fdd", "lve_mm2", "mve_mm", "fdd_mm2", "lip_mask", "upper_mask",
)


def save_array(path: str | Path, array: np.ndarray) -> Path:
    """``np.save`` (no pickle) atomically, creating the folder (no partial files after a crash)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    return atomic_save_npy(p, array)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_json(path: str | Path, report: dict[str, Any]) -> Path:
    """The whole report as JSON (NaN written as null)."""

    def clean(x: Any) -> Any:
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(path, json.dumps(clean(report), indent=2, default=_json_default) + "\n")


def write_csv(path: str | Path, rows: list[dict[str, Any]]) -> Path:
    """One row per sequence with :data:`CSV_COLUMNS` (missing values empty)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(CSV_COLUMNS), extrasaction="ignore")
    w.writeheader()
    for row in rows:
        w.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in CSV_COLUMNS})
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(path, buf.getvalue())


def format_table(report: dict[str, Any]) -> str:
    """A human-readable summary: headline metrics in data units, mm and paper-table scales, and the masks."""
    m = report["metrics"]
    lines = [
        f"scantalk evaluate: {report.get('dataset', '?')} [{report.get('split', '?')}"
        f" / {report.get('protocol', '?')}], {m['sequences']} sequences, {m['frames']} frames",
        "",
        f"{'metric':<9} {'value (data units)':>22} {'mm variant':>22} {'paper table':>20}",
        f"{'-' * 9} {'-' * 22} {'-' * 22} {'-' * 20}",
        f"{'LVE':<9} {m['lve']:>17.6e} m^2 {m['lve_mm2']:>17.6f} mm^2 {m['lve_paper']:>11.4f} x1e-5",
        f"{'':<9} {'':>22} {m['lve_rms_mm']:>17.6f} mm   {'(sqrt)':>20}",
        f"{'MVE':<9} {m['mve']:>17.6e} m   {m['mve_mm']:>17.6f} mm   {m['mve_paper']:>11.4f} x1e-3",
        f"{'FDD':<9} {m['fdd']:>17.6e} m^2 {m['fdd_mm2']:>17.6f} mm^2 {m['fdd_paper']:>11.4f} x1e-7",
        f"{'|FDD|':<9} {m['abs_fdd']:>17.6e} m^2 {m['abs_fdd_mm2']:>17.6f} mm^2",
        "",
        "LVE: mean over frames of the max squared lip error; MVE: mean L2 error; FDD: signed upper-face",
        "dynamics deviation (ground truth minus prediction). Masks:",
    ]
    for key, masks in report.get("masks", {}).items():
        derived = " (derived automatically: no mask file)" if masks.get("derived") else ""
        lines.append(f"  {key}: lips {masks['lip_mask']} ({masks['lip_vertices']} vertices), upper face "
                     f"{masks['upper_mask']} ({masks['upper_vertices']} vertices){derived}")
    skipped = report.get("skipped", [])
    if skipped:
        lines.append(f"Skipped {len(skipped)} sequence(s):")
        for item in skipped[:10]:
            lines.append(f"  {item['name']}: {item['reason']}")
        if len(skipped) > 10:
            lines.append(f"  ... and {len(skipped) - 10} more (see the JSON report)")
    return "\n".join(lines)
