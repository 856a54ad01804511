"""Procedural speech-synchronised face animation with exact ground truth on any topology."""
