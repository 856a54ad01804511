"""The README's pose-identity block is what benchmarks/pose_identity.py prints from the committed
benchmarks/results/pose_identity.json, and its statistics and verdict follow the per-mesh rows."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np

from tests.support.scripts import load_script

ROOT = Path(__file__).resolve().parents[1]


def _doc() -> dict:
    return json.loads((ROOT / "benchmarks" / "results" / "pose_identity.json").read_text())


def test_pose_identity_block_is_generated_from_the_committed_results():
    bench = load_script("benchmarks/pose_identity.py")
    readme = (ROOT / "README.md").read_text()
    start, end = f"<!-- {bench.README_MARKER}:start -->", f"<!-- {bench.README_MARKER}:end -->"
    block = readme[readme.index(start) + len(start): readme.index(end)]
    assert bench.table(_doc()) in block


def test_family_statistics_are_the_rows_own():
    bench = load_script("benchmarks/pose_identity.py")
    doc = _doc()
    assert bench._summary(doc["rows"]) == doc["families"]
    voca = [r["fit"]["pitch"] for r in doc["rows"] if r["family"] == "VOCAset"]
    row = next(s for s in doc["families"] if s["family"] == "VOCAset" and s["method"] == "fit")
    assert row["meshes"] == len(voca) and abs(row["pitch_std"] - float(np.std(voca))) < 0.01


def test_the_verdict_follows_the_numbers():
    bench = load_script("benchmarks/pose_identity.py")
    doc = copy.deepcopy(_doc())
    for s in doc["families"]:
        if s["family"] == "VOCAset" and s["method"] == "fit_flame_reference":
            s["pitch_std"] = 0.1  # the FLAME reference would remove nearly all the spread
    assert "most of the spread is the reference face's shape" in bench.table(doc)
    for s in doc["families"]:
        if s["family"] == "VOCAset" and s["method"] == "fit_flame_reference":
            s["pitch_std"] = 9.0
    assert "narrows that spread without removing it" in bench.table(doc)
