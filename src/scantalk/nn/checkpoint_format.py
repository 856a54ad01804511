"""The file names and markers of a scantalk checkpoint directory (no torch: read by both engines)."""

from __future__ import annotations

__all__ = ["AUDIO_PREFIX", "CARD_NAME", "CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "CONFIG_NAME", "WEIGHTS_NAME"]

CHECKPOINT_FORMAT = "scantalk-checkpoint"
CHECKPOINT_VERSION = 1
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
CARD_NAME = "README.md"
#: state-dict prefix of the audio encoder's weights
AUDIO_PREFIX = "audio_encoder."
