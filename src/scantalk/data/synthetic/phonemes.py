"""Phoneme symbols (espeak-ng English mnemonics and ARPAbet) -> viseme classes.

A viseme here is a class of phonemes that look alike on the lips. Diphthongs map to two visemes
(the start and the end shape, with the fraction of the phone each takes). Unknown symbols fall
back to the longest known prefix, then to ``"sil"`` for pauses or ``"AH"`` (a neutral, slightly
open mouth) for anything else, so any espeak-ng version or aligner output can be animated.
"""

from __future__ import annotations

import re

#: every viseme class, in a fixed order
VISEMES: tuple[str, ...] = (
    "sil", "PP", "FF", "TH", "DD", "SS", "CH", "KK", "HH", "RR", "WW", "YY",
    "AA", "AE", "AH", "AX", "AO", "OW", "UW", "UH", "IY", "IH", "ER",
)

#: visemes of the bilabial stops/nasal (p, b, m): the lips must meet
BILABIAL = "PP"
#: visemes of open vowels: the jaw opens widely
OPEN_VOWELS: frozenset[str] = frozenset({"AA", "AE", "AO"})

# espeak-ng English mnemonics (phsource/ph_english*) -> [(viseme, fraction of the phone)]
_ESPEAK: dict[str, list[tuple[str, float]]] = {
    # pauses
    "_": [("sil", 1.0)], "_:": [("sil", 1.0)], "_!": [("sil", 1.0)], "_^_": [("sil", 1.0)], "?": [("sil", 1.0)],
    # consonants
    "p": [("PP", 1.0)], "b": [("PP", 1.0)], "m": [("PP", 1.0)],
    "f": [("FF", 1.0)], "v": [("FF", 1.0)],
    "T": [("TH", 1.0)], "D": [("TH", 1.0)],
    "t": [("DD", 1.0)], "d": [("DD", 1.0)], "n": [("DD", 1.0)], "l": [("DD", 1.0)], "t#": [("DD", 1.0)],
    "d#": [("DD", 1.0)], "n-": [("DD", 1.0)], "l/": [("DD", 1.0)], "l-": [("DD", 1.0)], "*": [("DD", 1.0)],
    "s": [("SS", 1.0)], "z": [("SS", 1.0)],
    "S": [("CH", 1.0)], "Z": [("CH", 1.0)], "tS": [("CH", 1.0)], "dZ": [("CH", 1.0)],
    "k": [("KK", 1.0)], "g": [("KK", 1.0)], "N": [("KK", 1.0)], "x": [("KK", 1.0)],
    "h": [("HH", 1.0)],
    "r": [("RR", 1.0)], "r-": [("RR", 1.0)], "R": [("RR", 1.0)],
    "w": [("WW", 1.0)], "W": [("WW", 1.0)],
    "j": [("YY", 1.0)],
    # vowels
    "a": [("AE", 1.0)], "aa": [("AA", 1.0)], "A:": [("AA", 1.0)], "A@": [("AA", 0.7), ("ER", 0.3)],
    "a#": [("AX", 1.0)], "@": [("AX", 1.0)], "@2": [("AX", 1.0)], "@5": [("AX", 1.0)],
    "@L": [("AX", 0.5), ("DD", 0.5)], "3": [("ER", 1.0)], "3:": [("ER", 1.0)], "V": [("AH", 1.0)],
    "E": [("AE", 1.0)], "e": [("AE", 1.0)], "e@": [("AE", 0.7), ("AX", 0.3)],
    "eI": [("AE", 0.55), ("IY", 0.45)], "aI": [("AA", 0.6), ("IY", 0.4)], "aU": [("AA", 0.6), ("UW", 0.4)],
    "aI@": [("AA", 0.5), ("IY", 0.3), ("AX", 0.2)], "aU@": [("AA", 0.5), ("UW", 0.3), ("AX", 0.2)],
    "i": [("IY", 1.0)], "i:": [("IY", 1.0)], "i@": [("IY", 0.6), ("AX", 0.4)], "i@3": [("IY", 0.6), ("ER", 0.4)],
    "I": [("IH", 1.0)], "I#": [("IH", 1.0)], "I2": [("IH", 1.0)],
    "0": [("AO", 1.0)], "O": [("AO", 1.0)], "O:": [("AO", 1.0)], "O@": [("AO", 0.7), ("ER", 0.3)],
    "o@": [("OW", 0.7), ("ER", 0.3)], "OI": [("AO", 0.6), ("IY", 0.4)],
    "oU": [("OW", 0.6), ("UW", 0.4)], "o": [("OW", 1.0)], "u:": [("UW", 1.0)], "u": [("UW", 1.0)],
    "U": [("UH", 1.0)], "U@": [("UH", 0.6), ("AX", 0.4)], "ju:": [("YY", 0.3), ("UW", 0.7)],
}

# ARPAbet (CMUdict / pocketsphinx) -> [(viseme, fraction)]
_ARPABET: dict[str, list[tuple[str, float]]] = {
    "SIL": [("sil", 1.0)], "SP": [("sil", 1.0)], "SPN": [("sil", 1.0)], "NSN": [("sil", 1.0)], "+NSN+": [("sil", 1.0)],
    "P": [("PP", 1.0)], "B": [("PP", 1.0)], "M": [("PP", 1.0)], "EM": [("AX", 0.4), ("PP", 0.6)],
    "F": [("FF", 1.0)], "V": [("FF", 1.0)],
    "TH": [("TH", 1.0)], "DH": [("TH", 1.0)],
    "T": [("DD", 1.0)], "D": [("DD", 1.0)], "N": [("DD", 1.0)], "L": [("DD", 1.0)], "DX": [("DD", 1.0)],
    "EN": [("AX", 0.4), ("DD", 0.6)], "EL": [("AX", 0.4), ("DD", 0.6)], "NX": [("DD", 1.0)],
    "S": [("SS", 1.0)], "Z": [("SS", 1.0)],
    "SH": [("CH", 1.0)], "ZH": [("CH", 1.0)], "CH": [("CH", 1.0)], "JH": [("CH", 1.0)],
    "K": [("KK", 1.0)], "G": [("KK", 1.0)], "NG": [("KK", 1.0)], "Q": [("sil", 1.0)],
    "HH": [("HH", 1.0)], "R": [("RR", 1.0)], "W": [("WW", 1.0)], "Y": [("YY", 1.0)],
    "AA": [("AA", 1.0)], "AE": [("AE", 1.0)], "AH": [("AH", 1.0)], "AX": [("AX", 1.0)], "AXR": [("ER", 1.0)],
    "AO": [("AO", 1.0)], "AW": [("AA", 0.6), ("UW", 0.4)], "AY": [("AA", 0.6), ("IY", 0.4)],
    "EH": [("AE", 1.0)], "ER": [("ER", 1.0)], "EY": [("AE", 0.55), ("IY", 0.45)],
    "IH": [("IH", 1.0)], "IX": [("IH", 1.0)], "IY": [("IY", 1.0)],
    "OW": [("OW", 0.6), ("UW", 0.4)], "OY": [("AO", 0.6), ("IY", 0.4)],
    "UH": [("UH", 1.0)], "UW": [("UW", 1.0)], "UX": [("UW", 1.0)],
}

_STRESS = re.compile(r"[',%=\d]")


def espeak_to_visemes(symbol: str) -> list[tuple[str, float]]:
    """The visemes of one espeak-ng English phoneme mnemonic, as [(viseme, fraction)] summing to 1."""
    s = symbol.strip()
    if s in _ESPEAK:
        return list(_ESPEAK[s])
    if not s or s.startswith("_") or s in ("||", "|"):
        return [("sil", 1.0)]
    s2 = _STRESS.sub("", s)
    if s2 in _ESPEAK:
        return list(_ESPEAK[s2])
    for n in range(len(s2) - 1, 0, -1):  # longest known prefix
        if s2[:n] in _ESPEAK:
            return list(_ESPEAK[s2[:n]])
    return [("AH", 1.0)]


def arpabet_to_visemes(symbol: str) -> list[tuple[str, float]]:
    """The visemes of one ARPAbet phone (stress digits and case ignored), as [(viseme, fraction)]."""
    s = re.sub(r"\d", "", symbol.strip().upper())
    if s in _ARPABET:
        return list(_ARPABET[s])
    if not s or s.startswith("<") or s.startswith("+"):
        return [("sil", 1.0)]
    return [("AH", 1.0)]


def to_visemes(symbol: str, alphabet: str = "espeak") -> list[tuple[str, float]]:
    """Dispatch on ``alphabet`` (``"espeak"`` or ``"arpabet"``)."""
    if alphabet == "arpabet":
        return arpabet_to_visemes(symbol)
    return espeak_to_visemes(symbol)
