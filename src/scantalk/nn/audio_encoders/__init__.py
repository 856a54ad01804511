"""Implementation modules of :mod:`scantalk.nn.audio` (import from there)."""
