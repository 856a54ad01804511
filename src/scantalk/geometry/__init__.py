"""Surface geometry: mesh I/O, scan repair, alignment, DiffusionNet operators and their cache.

numpy/scipy only: nothing here imports torch models.
"""

from __future__ import annotations

import importlib
from typing import Any

from scantalk.geometry.mesh import Mesh

_LAZY = {
    "read_mesh": "scantalk.geometry.io",
    "write_mesh": "scantalk.geometry.io",
    "repair_mesh": "scantalk.geometry.repair",
    "RepairResult": "scantalk.geometry.repair",
    "compute_operators": "scantalk.geometry.operators",
    "SurfaceOperators": "scantalk.geometry.operators",
    "OperatorCache": "scantalk.geometry.cache",
    "get_operators": "scantalk.geometry.cache",
    "inspect_mesh": "scantalk.geometry.inspect",
}

__all__ = ["Mesh", *_LAZY]


def __getattr__(name: str) -> Any:
    # Lazy so that `import scantalk.geometry` stays cheap and submodules load on first use.
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'scantalk.geometry' has no attribute {name!r}")
