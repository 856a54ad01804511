"""Calibrate the pose fit's confidence ramps on a calibration run of the pose benchmark.

    python benchmarks/align.py --seed 1 --rotations 10 --cases-only --json benchmarks/results/align_calibration_run.json
    python benchmarks/align_calibrate.py benchmarks/results/align_calibration_run.json \\
        [--json benchmarks/results/align_calibration.json]

The confidence (``scantalk.geometry.face.pose._confidence``) is the product of three ramps: the
share of the reference face within 6 mm from ``lo`` to ``hi``, the cost margin over the best fit
more than 30 degrees away up to ``m``, and the nose standing out of the cheeks from 10 to 20 mm.
For every (lo, hi, m) on a grid this recomputes each case's confidence from the inliers, margin and
nose stored in the run, takes the case as confident when that reaches the threshold and the fit's
units would be sure (``units_sure``), and counts it right when the fit, used as a trusted fit
would be, is within the benchmark's bounds (rotation <= 10 degrees, the scale its units give <=
10 %). Chosen: the ramps that mark the most right cases confident with the confident-but-wrong
rate at most half the issue's 1 % bound, so the run it is reported on (another seed) has room.
Prints the chosen ramps beside the ones in the code and writes the JSON.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from align import ROT_TOL_DEG, SCALE_TOL  # the pose benchmark's bounds

from scantalk.geometry.face import CONFIDENCE_THRESHOLD, pose

MAX_CONFIDENT_WRONG = 0.005
GRID_LO = np.round(np.arange(0.40, 0.81, 0.025), 3)
GRID_HI = np.round(np.arange(0.60, 0.96, 0.025), 3)
GRID_MARGIN_MM = np.round(np.arange(0.25, 2.51, 0.25), 3)


def load_cases(path: Path) -> dict[str, np.ndarray]:
    """The per-case arrays a confidence needs, from a ``benchmarks/align.py`` run."""
    rows = [c for m in json.loads(path.read_text())["meshes"] for c in m["cases"]]
    if not rows or "units_sure" not in rows[0]:
        raise SystemExit(f"{path}: no cases with 'units_sure' (run benchmarks/align.py from this version)")
    rows = [c for c in rows if c["fit_rot_err_deg"] is not None]
    return {
        "inliers": np.array([c["inliers"] for c in rows], float),
        "margin_mm": np.array([c["margin_mm"] for c in rows], float),
        "nose_mm": np.array([c["nose_prominence_mm"] for c in rows], float),
        "sure": np.array([bool(c["units_sure"]) for c in rows]),
        "right": np.array([c["fit_rot_err_deg"] <= ROT_TOL_DEG and c["trusted_scale_err"] <= SCALE_TOL for c in rows]),
    }


def confidence(cases: dict[str, np.ndarray], lo: float, hi: float, margin_mm: float) -> np.ndarray:
    """The pose fit's confidence of every case under the ramps (lo, hi, margin_mm)."""
    return pose._confidence(cases["inliers"], cases["margin_mm"] / 1000.0, cases["nose_mm"] / 1000.0,
                            inlier_ramp=(lo, hi), margin_m=margin_mm / 1000.0)


def score(cases: dict[str, np.ndarray], lo: float, hi: float, margin_mm: float) -> dict[str, float]:
    confident = (confidence(cases, lo, hi, margin_mm) >= CONFIDENCE_THRESHOLD) & cases["sure"]
    right = cases["right"]
    return {"lo": float(lo), "hi": float(hi), "margin_mm": float(margin_mm),
            "confident_wrong_rate": float((confident & ~right).mean()),
            "right_confident_share": float((confident & right).sum() / max(right.sum(), 1)),
            "confident_rate": float(confident.mean())}


def calibrate(cases: dict[str, np.ndarray]) -> tuple[dict[str, float], list[dict[str, float]]]:
    """(the chosen ramps' score, every grid point's score)."""
    grid = [score(cases, lo, hi, m) for lo, hi, m in itertools.product(GRID_LO, GRID_HI, GRID_MARGIN_MM) if hi > lo + 0.05]
    ok = [g for g in grid if g["confident_wrong_rate"] <= MAX_CONFIDENT_WRONG]
    if not ok:
        raise SystemExit("no ramps keep confident-but-wrong under the bound")
    # most right cases confident; ties: the fewer confident-but-wrong, then the stricter ramps
    best = max(ok, key=lambda g: (round(g["right_confident_share"], 6), -g["confident_wrong_rate"], g["lo"], g["margin_mm"]))
    return best, grid


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="a benchmarks/align.py JSON (the calibration seed)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    cases = load_cases(a.run)
    best, grid = calibrate(cases)
    current = score(cases, pose._CONF_INLIERS[0], pose._CONF_INLIERS[1], 1000 * pose._CONF_MARGIN_M)
    print(f"{len(cases['right'])} cases, {100 * cases['right'].mean():.1f} % right if the fit is trusted")
    print("| ramps | inliers | margin | confident but wrong | right cases confident | confident |")
    print("|---|---|---|---:|---:|---:|")
    for label, g in (("in the code", current), ("calibrated", best)):
        print(f"| {label} | {g['lo']:.3f} - {g['hi']:.3f} | {g['margin_mm']:.2f} mm | "
              f"{100 * g['confident_wrong_rate']:.2f} % | {100 * g['right_confident_share']:.1f} % | "
              f"{100 * g['confident_rate']:.1f} % |")
    if a.json:
        a.json.write_text(json.dumps({"run": str(a.run), "cases": len(cases["right"]),
                                      "max_confident_wrong": MAX_CONFIDENT_WRONG, "threshold": CONFIDENCE_THRESHOLD,
                                      "in_the_code": current, "calibrated": best, "grid_points": len(grid)},
                                     indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
