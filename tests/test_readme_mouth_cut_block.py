"""The README's mouth-cut table is what benchmarks/mouth_cut.py prints from the committed
benchmarks/results/mouth_cut.json (no number in it is typed by hand)."""

from __future__ import annotations

import json
from pathlib import Path

from tests.support.scripts import load_script

ROOT = Path(__file__).resolve().parents[1]


def test_mouth_cut_block_is_generated_from_the_committed_results():
    bench = load_script("benchmarks/mouth_cut.py")
    doc = json.loads((ROOT / "benchmarks" / "results" / "mouth_cut.json").read_text())
    readme = (ROOT / "README.md").read_text()
    start, end = f"<!-- {bench.README_MARKER}:start -->", f"<!-- {bench.README_MARKER}:end -->"
    block = readme[readme.index(start) + len(start): readme.index(end)]
    assert bench.table(doc) in block
    # the counts in the table are the rows' own verdicts
    assert f"| zipped slits | this version | {len(doc['zipped_slits'])} | {sum(r['ok'] for r in doc['zipped_slits'])} |" in block
    rows = doc["zipped_slits"] + doc["closed"]
    if "baseline" in doc:  # the earlier code, measured by the same script, is shown beside it
        b = doc["baseline"]
        assert f"| zipped slits | {b['label']} | {len(b['zipped_slits'])} | {sum(r['ok'] for r in b['zipped_slits'])} |" in block
        rows += b["zipped_slits"] + b["closed"]
    for r in rows:
        lo, hi = doc["width_bounds_mm"]
        assert r["ok"] == bool(r["cut"] and lo <= r["width_mm"] <= hi)
