"""Standalone libespeak-ng runner (stdlib only), used by :mod:`scantalk.data.tts`.

libespeak-ng keeps state between utterances (its pitch flutter runs on), so the same text and voice
give slightly different samples and event times the second time in one process. To make the
synthetic dataset byte-reproducible, each utterance is rendered by running this file in a fresh
interpreter: ``python _espeak_worker.py`` reads a JSON request on stdin and writes
``<8-byte little-endian JSON length><JSON {"rate", "events", "error"}><int16 PCM>`` to stdout.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import struct
import sys

AUDIO_OUTPUT_SYNCHRONOUS = 2
INIT_PHONEME_EVENTS = 0x0001
INIT_DONT_EXIT = 0x8000
EVENT_LIST_TERMINATED = 0
EVENT_WORD = 1
EVENT_PHONEME = 7
POS_CHARACTER = 1
CHARS_UTF8 = 1
PARAM_RATE, PARAM_VOLUME, PARAM_PITCH, PARAM_RANGE, PARAM_WORDGAP = 1, 2, 3, 4, 7


class _Id(ctypes.Union):
    _fields_ = [("number", ctypes.c_int), ("name", ctypes.c_char_p), ("string", ctypes.c_char * 8)]


class _Event(ctypes.Structure):
    _fields_ = [
        ("type", ctypes.c_int),
        ("unique_identifier", ctypes.c_uint),
        ("text_position", ctypes.c_int),
        ("length", ctypes.c_int),
        ("audio_position", ctypes.c_int),
        ("sample", ctypes.c_int),
        ("user_data", ctypes.c_void_p),
        ("id", _Id),
    ]


CALLBACK = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int, ctypes.POINTER(_Event))


class Engine:
    """One initialised libespeak-ng with a callback that collects PCM bytes and events."""

    def __init__(self) -> None:
        lib = None
        errors = []
        for name in ("libespeak-ng.so.1", ctypes.util.find_library("espeak-ng")):
            if not name:
                continue
            try:
                lib = ctypes.CDLL(name)
                break
            except OSError as exc:
                errors.append(str(exc))
        if lib is None:
            raise OSError("libespeak-ng is not installed (apt-get install espeak-ng): " + "; ".join(errors))
        lib.espeak_Initialize.restype = ctypes.c_int
        lib.espeak_Initialize.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_char_p, ctypes.c_int]
        lib.espeak_SetSynthCallback.argtypes = [CALLBACK]
        lib.espeak_SetVoiceByName.argtypes = [ctypes.c_char_p]
        lib.espeak_SetVoiceByName.restype = ctypes.c_int
        lib.espeak_SetParameter.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int]
        lib.espeak_Synth.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_uint, ctypes.c_int,
                                     ctypes.c_uint, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p]
        lib.espeak_Synth.restype = ctypes.c_int
        self.rate = lib.espeak_Initialize(AUDIO_OUTPUT_SYNCHRONOUS, 0, None, INIT_PHONEME_EVENTS | INIT_DONT_EXIT)
        if self.rate <= 0:
            raise OSError(f"espeak_Initialize failed ({self.rate}): is espeak-ng-data installed?")
        self.lib = lib
        self.pcm: list[bytes] = []
        self.events: list[list] = []
        self._cb = CALLBACK(self._callback)
        lib.espeak_SetSynthCallback(self._cb)

    def _callback(self, wav, num_samples, events):  # noqa: ANN001 - ctypes signature
        if num_samples > 0 and wav:
            self.pcm.append(ctypes.string_at(wav, 2 * num_samples))
        i = 0
        while events[i].type != EVENT_LIST_TERMINATED:
            ev = events[i]
            if ev.type == EVENT_PHONEME:
                name = bytes(ev.id.string).split(b"\0")[0].decode("ascii", "replace")
                self.events.append(["phone", int(ev.sample), name])
            elif ev.type == EVENT_WORD:
                self.events.append(["word", int(ev.sample), int(ev.id.number)])
            i += 1
        return 0

    def set_voice(self, name: str) -> bool:
        return self.lib.espeak_SetVoiceByName(name.encode("ascii")) == 0

    def synth(self, text: str, voice: str, rate: int, pitch: int, range_: int, word_gap: int) -> dict:
        self.pcm, self.events = [], []
        if not self.set_voice(voice):
            return {"error": f"espeak-ng has no voice {voice!r} (see `espeak-ng --voices=en`)"}
        for param, value in ((PARAM_RATE, rate), (PARAM_PITCH, pitch), (PARAM_RANGE, range_),
                             (PARAM_VOLUME, 100), (PARAM_WORDGAP, word_gap)):
            self.lib.espeak_SetParameter(param, int(value), 0)
        data = text.encode("utf-8") + b"\0"
        buf = ctypes.create_string_buffer(data, len(data))
        err = self.lib.espeak_Synth(buf, len(data), 0, POS_CHARACTER, 0, CHARS_UTF8, None, None)
        self.lib.espeak_Synchronize()
        if err != 0:
            return {"error": f"espeak_Synth failed with code {err} for voice {voice!r}"}
        return {"rate": self.rate, "events": self.events, "pcm": b"".join(self.pcm)}


def main() -> int:
    request = json.loads(sys.stdin.buffer.read().decode("utf-8"))
    out = sys.stdout.buffer
    try:
        engine = Engine()
        if request.get("op") == "voices":
            names = [n for n in request["names"] if engine.set_voice(n)]
            result = {"voices": names, "pcm": b""}
        else:
            result = engine.synth(request["text"], request["voice"], request["rate"], request["pitch"],
                                  request["range"], request["word_gap"])
    except OSError as exc:
        result = {"error": str(exc)}
    pcm = result.pop("pcm", b"")
    header = json.dumps(result).encode("utf-8")
    out.write(struct.pack("<Q", len(header)) + header + pcm)
    out.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
