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
