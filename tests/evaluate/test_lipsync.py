"""Lip-sync scores: voice activity and time shifts score at chance, the rig oracle scores high."""

from __future__ import annotations

import numpy as np
import pytest

from scantalk.data.alignments import PhoneInterval, read_phone_alignment
from scantalk.data.synthetic.articulation import num_frames_for_duration, phones_to_tracks
from scantalk.data.synthetic.head import procedural_head
from scantalk.data.synthetic.rig import FaceRig
from scantalk.errors import DataError
from scantalk.evaluate.lipsync import (
    circular_shifts,
    lip_gap,
    lip_vertices,
    phone_frames,
    pool_scores,
    score_gap,
    voice_activity,
)

FPS = 30.0
_CONSONANTS = ["P", "B", "M", "T", "D", "S", "K", "N", "L", "F", "W", "R", "SH"]
_VOWELS = ["AA", "AE", "AH", "AO", "IY", "IH", "UW", "EH", "OW", "AY"]


def _alignment(seed: int, seconds: float = 9.0) -> list[PhoneInterval]:
    """A made-up ARPAbet alignment: CV(C) words of realistic phone durations, with pauses."""
    rng = np.random.default_rng(seed)
    t = 0.5
    phones = [PhoneInterval("<sil>", "SIL", 0.0, t)]
    while t < seconds - 1.0:
        for _ in range(int(rng.integers(3, 8))):  # a phrase of words
            word = f"w{len(phones)}"
            for _ in range(int(rng.integers(1, 3))):
                c = _CONSONANTS[int(rng.integers(len(_CONSONANTS)))]
                v = _VOWELS[int(rng.integers(len(_VOWELS)))]
                for ph, d in ((c, rng.uniform(0.06, 0.11)), (v, rng.uniform(0.09, 0.2))):
                    phones.append(PhoneInterval(word, ph, t, t + d))
                    t += d
        d = rng.uniform(0.3, 0.6)
        phones.append(PhoneInterval("<sil>", "SIL", t, t + d))
        t += d
    return phones


def _oracle(seed: int = 0) -> tuple[np.ndarray, list[PhoneInterval], object]:
    """The procedural rig on a procedural head driven by the true alignment: (gap, phones, lips)."""
    phones = _alignment(seed)
    T = num_frames_for_duration(phones[-1].end, FPS)
    head = procedural_head(seed=seed + 1, resolution=2500)
    tracks = phones_to_tracks([(p.phone, p.start, p.end) for p in phones], T, FPS, alphabet="arpabet")
    verts = FaceRig.build(head).animate(tracks)
    lips = lip_vertices(head.vertices, head.faces)
    return lip_gap(verts, lips.upper, lips.lower), phones, lips


def test_phone_frames_cover_short_phones():
    p = PhoneInterval("a", "P", 1.01, 1.02)  # shorter than a frame: the nearest frame
    assert phone_frames(p, FPS, 100).tolist() == [30]
    assert phone_frames(PhoneInterval("a", "AA", 0.0, 0.1), FPS, 100).tolist() == [0, 1, 2]
    assert phone_frames(PhoneInterval("a", "AA", 5.0, 6.0), FPS, 100).size == 0


def test_rig_oracle_scores_high_and_above_chance():
    gap, phones, lips = _oracle(0)
    assert lips.kind == "inner"
    s = score_gap(gap, phones, FPS, mouth_width=lips.width)
    assert s["opening_mm"] > 3.0 and 0.05 < s["opening_rel"] < 0.5
    assert s["closure"] >= 0.9 and s["closure"] - s["closure_chance"] >= 0.2
    assert s["r_speech"] >= 0.5 and s["r_speech"] - s["r_speech_chance"] >= 0.3
    assert s["bilabials"] >= 5


def test_shifted_oracle_scores_at_chance():
    gap, phones, _ = _oracle(1)
    s = score_gap(gap, phones, FPS)
    shifted = [score_gap(np.roll(gap, int(sec * FPS)), phones, FPS) for sec in (1.1, 2.3, 3.5, 4.7, 5.9)]
    r = np.mean([x["r_speech"] for x in shifted])
    closure = np.mean([x["closure"] for x in shifted])
    # out of sync: far below the synchronised output, about at the chance level
    assert r < s["r_speech"] - 0.4 and abs(r - s["r_speech_chance"]) < 0.15
    assert closure < s["closure"] - 0.15 and abs(closure - s["closure_chance"]) < 0.2


@pytest.mark.parametrize("smooth", [False, True])
def test_voice_activity_scores_at_chance(smooth):
    phones = _alignment(2)
    T = num_frames_for_duration(phones[-1].end, FPS)
    va = 0.008 * voice_activity(phones, FPS, T)
    if smooth:  # opening ramps at the start and end of each phrase
        k = np.hanning(9)
        va = np.convolve(va, k / k.sum(), mode="same")
    s = score_gap(va, phones, FPS)
    assert s["opening_mm"] > 5.0  # it opens the mouth ...
    assert abs(s["r_speech"]) < 0.2  # ... but says nothing about which phone is spoken
    assert s["r_speech"] - s["r_speech_chance"] < 0.15
    assert s["closure"] - s["closure_chance"] < 0.1


def test_still_face_scores_nothing():
    phones = _alignment(3)
    T = num_frames_for_duration(phones[-1].end, FPS)
    s = score_gap(np.full(T, 0.004), phones, FPS)
    assert s["opening_mm"] == 0.0 and s["r_speech"] == 0.0
    # a still mouth is "closed" within 1 mm at every bilabial, and just as often when shifted
    assert s["closure"] == s["closure_chance"] == 1.0


def test_shifts_and_pooling():
    sh = circular_shifts(300, FPS, max_shifts=1000)
    assert sh.min() == 15 and sh.max() == 285
    assert circular_shifts(20, FPS).size == 0
    a = {"opening_mm": 4.0, "opening_rel": 0.1, "closure": 1.0, "closure_chance": 0.5, "r_speech": 0.6,
         "r_speech_chance": 0.0, "bilabials": 3.0, "open_vowel_frames": 10.0, "speech_frames": 100.0}
    b = dict(a, closure=0.0, closure_chance=0.5, r_speech=0.2, bilabials=1.0, speech_frames=300.0)
    p = pool_scores([a, b])
    assert p["closure"] == pytest.approx(0.75) and p["r_speech"] == pytest.approx(0.3)
    assert p["bilabials"] == 4.0


def test_closed_lips_are_measured_on_the_outer_lips():
    head = procedural_head(seed=2, resolution=2500, mouth_opening=False)
    lips = lip_vertices(head.vertices, head.faces)
    assert lips.kind == "outer" and lips.upper.size and lips.lower.size
    assert head.vertices[lips.upper, 1].mean() > head.vertices[lips.lower, 1].mean()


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


@pytest.mark.shared
def test_rig_oracle_on_flame_sample_with_real_alignments(shared_file):
    """The issue's reference: the oracle on FLAME_sample with the three aligned clips reaches
    opening 3.8-5.6 mm, closure 1.0 (chance 0.54-0.68), r_speech 0.55-0.62. Our phone profile is
    smoothed within speech only (no voice activity in it), which gives the oracle a higher r."""
    from scantalk.geometry.io import read_mesh

    mesh = read_mesh(shared_file("data/meshes/flame/FLAME_sample.ply"))
    rig = FaceRig.build(mesh)
    lips = lip_vertices(mesh.vertices, mesh.faces)
    assert lips.kind == "inner"
    for clip in ("voca_test_sentence", "meshtalk_example_sentence", "scantalk_photo"):
        phones = read_phone_alignment(shared_file(f"data/audio/alignments/{clip}.tsv"))
        T = num_frames_for_duration(phones[-1].end, FPS)
        tracks = phones_to_tracks([(p.phone, p.start, p.end) for p in phones], T, FPS, alphabet="arpabet")
        s = score_gap(lip_gap(rig.animate(tracks), lips.upper, lips.lower), phones, FPS, mouth_width=lips.width)
        assert 3.0 <= s["opening_mm"] <= 8.0, (clip, s)
        assert s["closure"] == 1.0 and 0.4 <= s["closure_chance"] <= 0.85, (clip, s)
        assert 0.5 <= s["r_speech"] <= 0.95 and abs(s["r_speech_chance"]) < 0.1, (clip, s)
