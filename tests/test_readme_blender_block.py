"""The README's "In Blender" block is what scripts/blender_readme.py generates from the committed
docs/blender_results.json (no number in it is typed by hand), and it states the ARKit target by
the numbers."""

from __future__ import annotations

import json
from pathlib import Path

from tests.support.scripts import load_script

ROOT = Path(__file__).resolve().parents[1]


def test_blender_block_is_generated_from_the_committed_results():
    results = json.loads((ROOT / "docs" / "blender_results.json").read_text())
    readme = (ROOT / "README.md").read_text()
    begin, end = "<!-- blender:begin -->", "<!-- blender:end -->"
    block = readme[readme.index(begin) + len(begin) + 1: readme.index(end)]
    assert block == load_script("scripts/blender_readme.py").readme_section(results)
    a = results["arkit"]
    relative = a["mouth_region"]["solve_mouth_weighted"]["relative"]
    assert a["met"] == (relative <= a["target_relative"])
    assert ("**met**" if a["met"] else "**missed**") in block
    # the solver's own error (motion in the span) is reported beside the model's
    assert "in_span_reference" in a["mouth_region"]
    assert f"{100 * a['mouth_region']['in_span_reference']['relative']:.1f} %" in block
