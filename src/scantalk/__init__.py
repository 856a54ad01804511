"""scantalk: speech-driven 3D face animation on any mesh topology.

Public API (small and stable):
    scantalk.animate(mesh, audio, ...) -> Animation
    scantalk.load_model(path) -> ScanTalk
    scantalk.read_mesh(path) -> Mesh
    scantalk.Animation(vertices, faces, fps, audio).save(path)
"""

from __future__ import annotations

import importlib
from typing import Any

from scantalk.errors import (
    AudioError,
    CheckpointError,
    ConfigError,
    DataError,
    ExportError,
    MeshError,
    OperatorError,
    ScanTalkError,
)

from scantalk._version import __version__

_LAZY = {
    "read_mesh": "scantalk.geometry.io",
    "write_mesh": "scantalk.geometry.io",
    "Mesh": "scantalk.geometry.mesh",
    "load_model": "scantalk.nn.checkpoint",
    "animate": "scantalk.pipeline",
    "Animation": "scantalk.animation",
}

__all__ = [
    "AudioError",
    "CheckpointError",
    "ConfigError",
    "DataError",
    "ExportError",
    "MeshError",
    "OperatorError",
    "ScanTalkError",
    "__version__",
    *_LAZY,
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'scantalk' has no attribute {name!r}")
