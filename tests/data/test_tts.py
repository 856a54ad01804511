"""espeak-ng speech with phoneme timings, sentences, and phoneme -> viseme mapping."""

from __future__ import annotations

import numpy as np
import pytest

from scantalk.data import tts as speech
from scantalk.data.synthetic.phonemes import (
    VISEMES,
    arpabet_to_visemes,
    espeak_to_visemes,
)
from scantalk.data.synthetic.sentences import Grammar, sentences
from scantalk.errors import AudioError, ConfigError

needs_espeak = pytest.mark.skipif(not speech.espeak_available(), reason="needs espeak-ng (apt-get install espeak-ng)")


@needs_espeak
def test_phoneme_events_are_increasing_and_inside_the_audio():
    utt = speech.synthesize("Bob made a map of the moon.", speech.Voice("en-us", rate=170))
    assert utt.sample_rate == 16000 and utt.audio.dtype == np.float32
    assert 0.8 < utt.duration < 3.0
    assert np.max(np.abs(utt.audio)) > 0.05 and np.max(np.abs(utt.audio)) <= 1.0
    starts = np.array([p.start for p in utt.phones])
    ends = np.array([p.end for p in utt.phones])
    assert len(starts) >= 15
    assert np.all(np.diff(starts) >= 0) and np.all(ends >= starts)
    assert starts[0] >= 0 and ends[-1] <= utt.duration + 1e-9
    symbols = [p.symbol for p in utt.phones]
    assert symbols.count("m") == 3 and "b" in symbols  # made, map, moon; Bob


@needs_espeak
def test_same_text_and_voice_give_identical_audio_and_timings():
    a = speech.synthesize("Peter found a purple apple.", speech.Voice("en+f3", rate=180, pitch=70))
    b = speech.synthesize("Peter found a purple apple.", speech.Voice("en+f3", rate=180, pitch=70))
    assert a.audio.tobytes() == b.audio.tobytes()
    assert a.phones == b.phones
    c = speech.synthesize("Peter found a purple apple.", speech.Voice("en-us+m3", rate=150))
    assert c.audio.shape != a.audio.shape or not np.array_equal(c.audio, a.audio)


@needs_espeak
def test_voices_and_bad_input():
    voices = speech.english_voices()
    assert len(voices) >= 20 and "en-us" in voices and any("+f" in v for v in voices)
    with pytest.raises(AudioError):
        speech.synthesize("hello", speech.Voice("no-such-voice"))
    with pytest.raises(AudioError):
        speech.synthesize("   ")


def test_sentences_are_deterministic_distinct_and_split_by_vocabulary():
    a = sentences(30, seed=3)
    assert a == sentences(30, seed=3)
    assert a != sentences(30, seed=4)
    assert len(set(a)) == 30 and all(s[0].isupper() and s[-1] in ".!?" for s in a)
    train, held = Grammar("train"), Grammar("heldout")
    assert not set(train.nouns) & set(held.nouns) and not set(train.verbs) & set(held.verbs)
    with pytest.raises(ConfigError):
        sentences(2, vocabulary="nope")


def test_phonemes_map_to_known_visemes():
    assert espeak_to_visemes("m") == [("PP", 1.0)]
    assert espeak_to_visemes("f")[0][0] == "FF"
    assert [v for v, _ in espeak_to_visemes("aI")] == ["AA", "IY"]
    assert espeak_to_visemes("_:") == [("sil", 1.0)]
    assert arpabet_to_visemes("B") == [("PP", 1.0)] and arpabet_to_visemes("aa1")[0][0] == "AA"
    assert arpabet_to_visemes("SIL")[0][0] == "sil"
    for sym in ["p", "b", "u:", "oU", "3:", "w", "tS", "xyz?", "'a", "i@3"]:
        vis = espeak_to_visemes(sym)
        assert all(v in VISEMES for v, _ in vis) and abs(sum(f for _, f in vis) - 1.0) < 1e-9
