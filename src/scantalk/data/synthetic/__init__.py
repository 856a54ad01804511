"""Procedural speech-synchronised face animation with exact ground truth on any topology.

Pipeline: :mod:`.sentences` (word-list grammar) -> :mod:`.speech` (espeak-ng audio + phoneme events)
-> :mod:`.phonemes` (visemes) -> :mod:`.articulation` (coarticulated parameter tracks) -> :mod:`.rig`
(any mesh) or :mod:`.arkit` (52 ARKit blendshapes) -> :mod:`.generate` (the generic-layout dataset).
:mod:`.head` makes procedural faces, :mod:`.transfer` new topologies with exact correspondence,
:mod:`.render` / :mod:`.gallery` small PNG renders. See ``docs/synthetic.md``.

Names are imported lazily so that ``import scantalk.data.synthetic`` stays cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "procedural_head": "head", "HeadParams": "head", "TRIANGULATIONS": "head",
    "FaceRig": "rig", "locate_mouth": "rig", "MouthFrame": "rig",
    "ArkitRig": "arkit",
    "PARAMS": "articulation", "Style": "articulation", "phones_to_tracks": "articulation",
    "articulation_tracks": "articulation", "segments_from_phones": "articulation",
    "Voice": "speech", "synthesize": "speech", "english_voices": "speech", "espeak_available": "speech",
    "decimate": "transfer", "subdivide": "transfer", "Correspondence": "transfer",
    "SynthConfig": "generate", "write_dataset": "generate",
    "render": "render", "write_png": "render",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        module = importlib.import_module(f"{__name__}.{_EXPORTS[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
