"""benchmarks/align.py: each failed pose case is counted under its first cause, once."""

from __future__ import annotations

from tests.support.scripts import load_script


def _case(rot: float, scale: float, kind: str = "m") -> dict:
    return {"rot_err_deg": rot, "scale_err": scale, "kind": kind, "ok": rot <= 10.0 and scale <= 0.1}


def test_failed_cases_are_split_by_their_first_cause():
    bench = load_script("benchmarks/align.py")
    results = [
        {"name": "a", "cases": [_case(3.0, 0.0), _case(3.0, 0.3, "x"), _case(3.0, 0.2, "x"), _case(12.0, 0.3),
                                _case(170.0, 0.0)]},
        {"name": "b", "cases": [_case(2.0, 0.5, "x"), _case(3.0, 0.2, "cm"), _case(40.0, 0.0), _case(11.0, 0.0)]},
    ]
    rows = {r["cause"].split(" (")[0]: r for r in bench.failure_causes(results)}
    assert [r["cases"] for r in rows.values()] == [3, 1, 2, 1, 1]  # every failed case once; the passing one nowhere
    arbitrary = rows["scale only, arbitrary factor"]
    assert arbitrary["most_on"] == [{"mesh": "a", "cases": 2}, {"mesh": "b", "cases": 1}]
    assert abs(arbitrary["share"] - 3 / 9) < 1e-12
    assert rows["rotation 10-15 deg"]["scale_also_wrong"] == 1  # a's 12-degree case has its scale wrong too
    assert rows["rotation over 135 deg"]["most_on"] == [{"mesh": "a", "cases": 1}]
