"""Text to speech with phoneme timings, through libespeak-ng's C API (ctypes): ``scantalk animate --text``
and the synthetic-data generator (:mod:`scantalk.data.synthetic`) both use it.

``synthesize(text, voice)`` returns 16 kHz mono float32 audio and the list of phonemes that
espeak-ng reports through its phoneme events (``espeakINITIALIZE_PHONEME_EVENTS``), each with
its start and end time in seconds. Voices ("speakers") are espeak-ng voice names with an
optional variant (``"en-us+f3"``) plus rate / pitch / range parameters.

Needs Debian's ``espeak-ng`` / ``libespeak-ng1`` (``apt-get install espeak-ng``). libespeak-ng keeps
state between utterances (its pitch flutter runs on), so each utterance is rendered in a fresh
interpreter (``_espeak_worker.py``, stdlib only, ~30 ms): the same text and voice always give the
same samples and event times, which keeps the synthetic dataset byte-reproducible.
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from scantalk.constants import SAMPLE_RATE
from scantalk.data.audio import load_audio_array
from scantalk.errors import AudioError

#: English base voices of espeak-ng's own (non-MBROLA) voice set ("en" is British English)
BASE_VOICES: tuple[str, ...] = (
    "en-us", "en", "en-gb-scotland", "en-gb-x-rp", "en-gb-x-gbclan", "en-gb-x-gbcwmd",
    "en-029", "en-us-nyc",
)
# language tags that espeak-ng's SetVoiceByName does not accept as names
_ALIASES = {"en-gb": "en", "en-uk": "en", "en-GB": "en"}
#: espeak-ng voice variants (``voices/!v``) used as speaker timbres
VARIANTS: tuple[str, ...] = (
    "", "m1", "m2", "m3", "m4", "m5", "m6", "m7", "f1", "f2", "f3", "f4", "f5",
    "klatt", "klatt2", "klatt3", "croak", "iven", "john", "max", "paul", "linda",
    "anika", "belinda", "david", "edward", "steph", "steph2", "robert", "adam", "benjamin",
)


@dataclass(frozen=True)
class Phone:
    """One phoneme with its timing: ``symbol`` (espeak mnemonic or ARPAbet), ``start``/``end`` in s."""

    symbol: str
    start: float
    end: float
    word: int = -1


@dataclass(frozen=True)
class Voice:
    """A TTS "speaker": espeak-ng voice name (``"en-us+f3"``), words per minute, pitch and range (0-100)."""

    name: str = "en-us"
    rate: int = 165
    pitch: int = 50
    range: int = 50
    word_gap: int = 0

    @property
    def key(self) -> str:
        """A file-name-safe identifier of this speaker."""
        return f"{self.name.replace('+', '_')}_r{self.rate}_p{self.pitch}_g{self.range}"


@dataclass(frozen=True)
class NeuralVoice:
    """A neural TTS speaker (:mod:`scantalk.data.neural_tts`): the voice ``name`` and its VITS
    sampling parameters: ``length_scale`` (> 1 speaks slower), ``noise_scale`` (timbre variation),
    ``noise_w`` (duration variation)."""

    name: str = "piper:en_US-joe-medium"
    length_scale: float = 1.0
    noise_scale: float = 0.667
    noise_w: float = 0.8

    @property
    def key(self) -> str:
        """A file-name-safe identifier of this speaker."""
        return (f"{self.name.replace(':', '_')}_l{self.length_scale:.2f}_n{self.noise_scale:.2f}"
                f"_w{self.noise_w:.2f}")


@dataclass
class Utterance:
    """Synthesised speech: ``audio`` (N,) float32 in [-1, 1] at ``sample_rate`` Hz and its ``phones``."""

    text: str
    voice: Voice | NeuralVoice
    audio: np.ndarray
    sample_rate: int
    phones: list[Phone] = field(default_factory=list)

    @property
    def duration(self) -> float:
        """Length of the audio in seconds."""
        return float(self.audio.shape[0]) / float(self.sample_rate)

    def phones_json(self) -> list[dict]:
        """The phones as JSON-serialisable dicts (times rounded to 0.1 ms)."""
        return [{"phone": p.symbol, "start": round(p.start, 4), "end": round(p.end, 4), "word": p.word}
                for p in self.phones]

    def voice_json(self) -> dict:
        return asdict(self.voice)


_WORKER = Path(__file__).with_name("_espeak_worker.py")


def _call_worker(request: dict, timeout: float = 120.0) -> tuple[dict, bytes]:
    """Run one request in a fresh interpreter (see ``_espeak_worker``): (header, int16 PCM bytes)."""
    try:
        proc = subprocess.run([sys.executable, "-I", str(_WORKER)], input=json.dumps(request).encode("utf-8"),
                              capture_output=True, timeout=timeout, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise AudioError(f"espeak-ng worker failed: {exc}") from exc
    out = proc.stdout
    if proc.returncode != 0 or len(out) < 8:
        raise AudioError(f"espeak-ng worker failed (exit {proc.returncode}): {proc.stderr.decode(errors='replace')[-500:]}")
    (n,) = struct.unpack("<Q", out[:8])
    header = json.loads(out[8:8 + n].decode("utf-8"))
    if "error" in header:
        raise AudioError(str(header["error"]))
    return header, out[8 + n:]


def espeak_available() -> bool:
    """True when libespeak-ng can be loaded and initialised."""
    try:
        _call_worker({"op": "voices", "names": ["en-us"]})
        return True
    except AudioError:
        return False


def synthesize(text: str, voice: Voice | None = None, *, sample_rate: int = SAMPLE_RATE) -> Utterance:
    """Speak ``text`` with espeak-ng and return the audio with its phoneme timings.

    Args:
        text: UTF-8 English text (one or more sentences).
        voice: the speaker; default ``Voice("en-us")``.
        sample_rate: rate of the returned audio in Hz (espeak renders at 22.05 kHz; resampled with soxr).

    Returns:
        an :class:`Utterance`: ``audio`` (N,) float32 in [-1, 1]; ``phones`` in time order, with
        ``start``/``end`` in seconds (end = start of the next event; pauses are ``"_"``/``"_:"``),
        all inside ``[0, duration]``.

    Raises:
        AudioError: empty text, an unknown voice, or a synthesis failure.
    """
    voice = voice or Voice()
    if not text or not text.strip():
        raise AudioError("synthesize: empty text")
    base, plus, variant = voice.name.partition("+")
    name = _ALIASES.get(base, base) + plus + variant
    header, pcm = _call_worker({"op": "synth", "text": text, "voice": name, "rate": voice.rate,
                                "pitch": voice.pitch, "range": voice.range, "word_gap": voice.word_gap})
    if not pcm:
        raise AudioError(f"espeak-ng produced no audio for {text!r} with voice {voice.name!r}")
    native = int(header["rate"])
    events = header["events"]
    raw = np.frombuffer(pcm, dtype="<i2").astype(np.float32) / 32768.0
    duration = raw.shape[0] / native
    audio = load_audio_array(raw, native, sample_rate, name=f"espeak-ng ({voice.name})")
    peak = float(np.max(np.abs(audio)))  # load_audio_array refuses empty audio and clips to [-1, 1]
    if peak > 0.99:
        audio = (audio * (0.99 / peak)).astype(np.float32)
    starts: list[tuple[float, str, int]] = []
    word = -1
    for kind, sample, value in events:
        if kind == "word":
            word += 1
            continue
        t = min(max(sample / native, 0.0), duration)
        starts.append((t, str(value), word))
    phones: list[Phone] = []
    for i, (t, sym, w) in enumerate(starts):
        end = starts[i + 1][0] if i + 1 < len(starts) else duration
        end = max(end, t)
        phones.append(Phone(sym, t, end, w))
    return Utterance(text=text, voice=voice, audio=audio, sample_rate=sample_rate, phones=phones)


_DATA_DIRS = ("/usr/lib/x86_64-linux-gnu/espeak-ng-data", "/usr/lib/aarch64-linux-gnu/espeak-ng-data",
              "/usr/share/espeak-ng-data", "/usr/local/share/espeak-ng-data")


def _variant_exists(variant: str) -> bool:
    import os

    dirs = [d for d in _DATA_DIRS if os.path.isdir(os.path.join(d, "voices", "!v"))]
    if not dirs:  # unknown install layout: trust the list
        return True
    return any(os.path.isfile(os.path.join(d, "voices", "!v", variant)) for d in dirs)


def english_voices(limit: int | None = None) -> list[str]:
    """Voice names ``base+variant`` that espeak-ng accepts, in a fixed order.

    espeak-ng silently ignores unknown variants, so each variant is checked against the
    installed ``voices/!v`` files and each base voice by setting it.
    """
    variants = [v for v in VARIANTS if not v or _variant_exists(v)]
    names = [base if not var else f"{base}+{var}" for base in BASE_VOICES for var in variants]
    header, _ = _call_worker({"op": "voices", "names": names})
    out = list(header["voices"])
    return out if limit is None else out[:limit]
