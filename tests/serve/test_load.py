"""20 concurrent clients against --workers 2 (tiny model): every job completes or gets 429."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.slow


def test_20_concurrent_clients_none_lost(tiny_server, bench, inputs):
    out = bench.run_load(tiny_server, inputs["small"], clients=20, text="Put the map back.")
    assert out["other_status"] == [], out
    assert out["accepted"] + out["refused_429"] == 20
    assert out["completed"] == out["accepted"] and out["failed"] == 0, out["errors"]
    assert out["lost"] == 0
    # Workers persist: memory after the burst stays near where it started.
    assert out["memory_mb_after"]["total"] < out["memory_mb_before"]["total"] + 400, out
    assert len(out["memory_mb_after"]["workers"]) == 2
