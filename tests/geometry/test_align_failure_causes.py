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


def test_the_frame_line_sets_the_truths_own_spread_beside_the_fits_error():
    bench = load_script("benchmarks/align.py")
    frames = [{"family": "Multiface", "subjects": 3, "median_deg": 1.8, "max_deg": 3.5,
               "per_subject_deg": {"20171024": 1.8, "20180226": 3.5, "20180227": 1.0}}]
    meshes = [{"name": "multiface_20180226", "rotation_ref": "known frame", "cases": [_case(10.0, 0), _case(12.0, 0)]},
              {"name": "multiface_20171024", "rotation_ref": "known frame", "cases": [_case(4.0, 0)]},
              {"name": "spacetime_smile", "rotation_ref": "self", "cases": [_case(30.0, 0)]}]
    text = " ".join(bench._frames_lines({"frames": frames, "meshes": meshes}))
    assert "Multiface median 1.8 deg, max 3.5 deg (3 subjects)" in text
    assert "multiface_20180226, is 3.5 deg from the Multiface mean" in text and "median error on it is 11.0 deg" in text
    assert bench._frames_lines({"meshes": meshes}) == []  # an older JSON without the frame checks: no line
