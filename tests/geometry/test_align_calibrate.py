"""benchmarks/align_calibrate.py: confidence ramps chosen on a calibration run's stored cases."""

from __future__ import annotations

import json

import numpy as np

from tests.support.scripts import load_script


def _run(tmp_path, n: int = 400, seed: int = 0):
    # right fits have high inlier shares and margins; wrong ones overlap them only at the low end
    rng = np.random.default_rng(seed)
    right = rng.random(n) < 0.8
    inliers = np.where(right, rng.uniform(0.6, 0.9, n), rng.uniform(0.45, 0.72, n))
    margin = np.where(right, rng.uniform(0.5, 3.0, n), rng.uniform(0.0, 1.0, n))
    cases = [{"inliers": float(i), "margin_mm": float(m), "nose_prominence_mm": 30.0, "units_sure": True,
              "fit_rot_err_deg": 3.0 if r else 120.0, "trusted_scale_err": 0.0}
             for i, m, r in zip(inliers, margin, right)]
    path = tmp_path / "run.json"
    path.write_text(json.dumps({"meshes": [{"name": "synthetic", "cases": cases}]}))
    return path


def test_the_chosen_ramps_keep_confident_wrong_under_the_bound_and_trust_right_fits(tmp_path):
    cal = load_script("benchmarks/align_calibrate.py")
    cases = cal.load_cases(_run(tmp_path))
    best, grid = cal.calibrate(cases)
    assert best["confident_wrong_rate"] <= cal.MAX_CONFIDENT_WRONG
    assert best["right_confident_share"] > 0.5  # the separable part of the right fits is trusted
    # no grid point within the bound trusts more of the right fits
    within = [g for g in grid if g["confident_wrong_rate"] <= cal.MAX_CONFIDENT_WRONG]
    assert max(g["right_confident_share"] for g in within) == best["right_confident_share"]
    # ramps that trust everything would be confidently wrong on every wrong fit
    loose = cal.score(cases, 0.0, 0.1, 0.01)
    assert loose["confident_wrong_rate"] > 0.1


def test_units_that_are_not_sure_are_never_confident(tmp_path):
    cal = load_script("benchmarks/align_calibrate.py")
    cases = cal.load_cases(_run(tmp_path))
    cases["sure"][:] = False
    assert cal.score(cases, 0.5, 0.8, 1.0)["confident_rate"] == 0.0
