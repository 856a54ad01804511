"""scantalk.cost: the calibrated time/memory model behind --max-vertices."""

from __future__ import annotations

import json

import pytest

from scantalk.assets import ASSETS
from scantalk.cost import cost_constants, estimate_cost


def test_constants_are_stored_with_how_they_were_measured():
    doc = json.loads((ASSETS / "cost_model.json").read_text())
    assert doc["how"] and doc["measured"] and doc["cases"]
    assert all(v > 0 for v in cost_constants().values())


def test_estimate_is_linear_and_follows_threads_and_load():
    a = estimate_cost(10_000, 300, threads=1, load=0.0, cores=2)
    b = estimate_cost(20_000, 300, threads=1, load=0.0, cores=2)
    c = estimate_cost(10_000, 600, threads=1, load=0.0, cores=2)
    assert b["cpu_seconds"] > a["cpu_seconds"] and c["cpu_seconds"] > a["cpu_seconds"]
    assert b["memory_mb"] > a["memory_mb"] and c["memory_mb"] > a["memory_mb"]
    busy = estimate_cost(10_000, 300, threads=1, load=5.0, cores=2)
    assert busy["cpu_seconds"] == pytest.approx(a["cpu_seconds"])
    assert busy["seconds"] == pytest.approx(a["cpu_seconds"] * 3.0)  # a fair share of 2 cores among 6 threads
    two = estimate_cost(10_000, 300, threads=2, load=0.0, cores=2)
    assert two["seconds"] == pytest.approx(a["seconds"] / 2)


def test_the_per_frame_term_runs_on_the_frame_workers():
    """Beside a busy process the automatic plan keeps 1 intra-op thread but 2 frame workers: only the
    decoder's (per vertex and frame) CPU time is shared over both cores."""
    auto = estimate_cost(10_000, 300, load=1.0, cores=2)
    one = estimate_cost(10_000, 300, threads=1, load=1.0, cores=2)
    assert (auto["threads"], auto["frame_workers"], one["frame_workers"]) == (1, 2, 1)
    assert auto["cpu_seconds"] == pytest.approx(one["cpu_seconds"])
    assert one["seconds"] == pytest.approx(one["cpu_seconds"])  # 1 thread beside a load of 1: a whole core
    per_frame = cost_constants()["cpu_per_vertex_frame_s"] * 10_000 * 300
    # 2 workers beside a load of 1 get a fair 2/3 of the 2 cores: 4/3 of a core for the per-frame term
    assert auto["seconds"] == pytest.approx(one["seconds"] - per_frame + per_frame * 3.0 / 4.0)
