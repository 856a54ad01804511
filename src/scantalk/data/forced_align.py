"""Phone timings of speech whose words are known: forced alignment with pocketsphinx.

``force_align(audio, sample_rate, text)`` returns the ARPAbet phones (stress digits removed,
silences ``SIL``) with start and end times in seconds, covering the whole clip. It is what gives a
voice that reports no phone events (a neural TTS voice, :mod:`scantalk.data.neural_tts`) the
timings the synthetic articulation needs.

pocketsphinx (the ``align`` extra, ``pip install pocketsphinx==5.1.1``) ships its US English
acoustic model and CMUdict pronunciation dictionary inside the wheel, so this works offline. The
first pass aligns the words (``set_align_text``), the second the phones inside them
(``set_alignment``); frames are 10 ms. Words outside the dictionary cannot be aligned and are
named in the error.
"""

from __future__ import annotations

import re
from functools import lru_cache

import numpy as np

from scantalk.data.alignments import PhoneInterval
from scantalk.data.audio import load_audio_array
from scantalk.errors import AudioError

__all__ = ["aligner_available", "force_align", "normalise_words", "unknown_words"]

_RATE = 16000  # the acoustic model's sample rate (Hz)
_FRAME_S = 0.01  # pocketsphinx frames (s)
_PAD_S = 0.25  # silence added before and after the clip for the search (s)
_NUMBERS = {"0": "zero", "1": "one", "2": "two", "3": "three", "4": "four", "5": "five", "6": "six",
            "7": "seven", "8": "eight", "9": "nine", "10": "ten"}


def aligner_available() -> bool:
    """True when pocketsphinx (and its bundled English model) can be imported."""
    try:
        import pocketsphinx  # noqa: F401
    except ImportError:
        return False
    return True


def normalise_words(text: str) -> list[str]:
    """The words of ``text`` as the dictionary spells them: lower case, punctuation dropped
    (apostrophes kept: "don't"), hyphens split, single digits spelled out."""
    words = []
    for token in re.split(r"[\s\-]+", text.lower()):
        token = re.sub(r"[^a-z0-9']", "", token).strip("'")
        if token:
            words.append(_NUMBERS.get(token, token))
    return words


@lru_cache(maxsize=1)
def _dictionary() -> frozenset[str]:
    import os

    from pocketsphinx import get_model_path

    path = os.path.join(get_model_path(), "en-us", "cmudict-en-us.dict")
    with open(path, encoding="utf-8") as fh:
        return frozenset(line.split(maxsplit=1)[0].split("(")[0] for line in fh if line.strip())


def unknown_words(text: str) -> list[str]:
    """The words of ``text`` (normalised) that the pronunciation dictionary lacks, sorted."""
    return sorted({w for w in normalise_words(text) if w not in _dictionary()})


def force_align(audio: np.ndarray, sample_rate: int, text: str, *, source: str = "<audio>") -> list[PhoneInterval]:
    """Align ``text`` to ``audio``: every phone and pause with its times (s), in time order.

    Args:
        audio: (N,) mono samples in [-1, 1] (or any layout :func:`~scantalk.data.audio.load_audio_array` takes).
        sample_rate: Hz (resampled to 16 kHz when different).
        text: the words spoken (punctuation and case are ignored).
        source: name of the audio in error messages.

    Returns:
        :class:`~scantalk.data.alignments.PhoneInterval` rows (word ``"<sil>"`` for pauses, phone
        ``SIL``), contiguous from 0 to the clip's end.

    Raises:
        AudioError: pocketsphinx missing, empty or silent audio, a word not in the dictionary, or
        no alignment found (the audio does not say the text).
    """
    try:
        import pocketsphinx
    except ImportError:
        raise AudioError("forced alignment needs pocketsphinx: pip install 'scantalk[align]'") from None
    a = load_audio_array(audio, sample_rate, _RATE, name=source)  # mono float32 at 16 kHz; empty / NaN refused
    peak = float(np.max(np.abs(a)))
    if peak <= 1e-4:
        raise AudioError(f"{source}: the audio is silent, nothing to align")
    words = normalise_words(text)
    if not words:
        raise AudioError(f"{source}: no words to align in {text!r}")
    unknown = unknown_words(text)
    if unknown:
        raise AudioError(f"{source}: not in the pronunciation dictionary, cannot align: {', '.join(unknown)}")
    # silence around the clip: speech that runs to the last sample leaves the phone search no frame to end in
    pad = np.zeros(int(_PAD_S * _RATE), np.float32)
    pcm = (np.clip(np.concatenate([pad, a, pad]) * (0.7 / peak), -1.0, 1.0) * 32767).astype(np.int16).tobytes()
    decoder = pocketsphinx.Decoder(lm=None, loglevel="FATAL")
    try:
        decoder.set_align_text(" ".join(words))
        decoder.start_utt()
        decoder.process_raw(pcm, full_utt=True)
        decoder.end_utt()
        if decoder.hyp() is None:
            raise AudioError(f"{source}: pocketsphinx found no alignment of {text!r} (does the audio say it?)")
        decoder.set_alignment()
        decoder.start_utt()
        decoder.process_raw(pcm, full_utt=True)
        decoder.end_utt()
    except RuntimeError as exc:  # pocketsphinx reports a failed search as a bare RuntimeError
        raise AudioError(f"{source}: pocketsphinx could not align the phones of {text!r} ({exc})") from None
    duration = len(a) / _RATE
    out: list[PhoneInterval] = []
    for word in decoder.get_alignment():
        name = re.sub(r"\(\d+\)$", "", word.name)
        for phone in word:
            start = max(phone.start * _FRAME_S - _PAD_S, 0.0)
            end = min((phone.start + phone.duration) * _FRAME_S - _PAD_S, duration)
            if end <= start:  # inside the added silence
                continue
            symbol = re.sub(r"\d", "", phone.name).upper()
            silent = symbol in ("SIL", "+NSN+", "+SPN+") or name in ("<sil>", "<s>", "</s>")
            out.append(PhoneInterval("<sil>" if silent else name, "SIL" if silent else symbol, start, end))
    if not out:
        raise AudioError(f"{source}: pocketsphinx returned an empty alignment")
    # contiguous from 0 to the end of the clip (the last frame may fall short of the samples)
    rows = [PhoneInterval("<sil>", "SIL", 0.0, out[0].start)] if out[0].start > 0 else []
    rows += out
    if rows[-1].end < duration:
        rows.append(PhoneInterval("<sil>", "SIL", rows[-1].end, duration))
    return [PhoneInterval(r.word, r.phone, r.start, min(r.end, duration)) for r in rows if r.end > r.start]
