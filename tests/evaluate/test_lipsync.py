"""Lip-sync scores against phone alignments."""

from __future__ import annotations

import numpy as np
import pytest

from scantalk.data.alignments import PhoneInterval, read_phone_alignment
from scantalk.errors import DataError
from scantalk.evaluate.lipsync import expected_opening, lipsync_scores

PHONES = [
    PhoneInterval("<sil>", "SIL", 0.0, 0.3),
    PhoneInterval("ma", "M", 0.3, 0.4),
    PhoneInterval("ma", "AA", 0.4, 0.6),
    PhoneInterval("pa", "P", 0.6, 0.7),
    PhoneInterval("pa", "AA", 0.7, 0.9),
    PhoneInterval("<sil>", "SIL", 0.9, 1.2),
]


def _sequence(opening: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two lip vertices whose vertical gap is 1 cm + the given opening (metres)."""
    T = len(opening)
    v = np.zeros((T, 2, 3))
    v[:, 0, 1] = 0.005
    v[:, 1, 1] = -0.005 - opening
    return v, np.array([0]), np.array([1])


def test_synchronised_motion_scores_high_and_reversed_scores_low():
    fps = 30.0
    T = 36
    good = 0.01 * expected_opening(PHONES, fps, T)
    v, up, lo = _sequence(good)
    s = lipsync_scores(v, up, lo, PHONES, fps)
    assert s["opening_correlation"] > 0.95
    assert s["bilabial_closure_rate"] == 1.0
    assert s["open_vowel_opening_mm"] > 5.0
    bad = 0.01 - good
    v, up, lo = _sequence(bad)
    s_bad = lipsync_scores(v, up, lo, PHONES, fps)
    assert s_bad["opening_correlation"] < -0.9
    assert s_bad["bilabial_closure_rate"] == 0.0


def test_still_face_has_zero_correlation():
    v, up, lo = _sequence(np.zeros(36))
    s = lipsync_scores(v, up, lo, PHONES, 30.0)
    assert s["opening_correlation"] == 0.0


def test_read_alignment(tmp_path):
    p = tmp_path / "a.tsv"
    p.write_text("word\tphone\tstart_s\tend_s\nhi\tHH\t0.0\t0.1\nhi\tAY1\t0.1\t0.3\n")
    phones = read_phone_alignment(p)
    assert [x.phone for x in phones] == ["HH", "AY"]
    assert phones[1].end == pytest.approx(0.3)
    p.write_text("word\tphone\tstart_s\tend_s\nhi\tHH\tzero\t0.1\n")
    with pytest.raises(DataError, match="not numbers"):
        read_phone_alignment(p)
    with pytest.raises(DataError, match="cannot read"):
        read_phone_alignment(tmp_path / "missing.tsv")


def test_real_alignments_parse(shared_file):
    phones = read_phone_alignment(shared_file("data/audio/alignments/voca_test_sentence.tsv"))
    assert any(p.phone == "M" for p in phones)
    assert all(b.start >= a.start for a, b in zip(phones, phones[1:]))
