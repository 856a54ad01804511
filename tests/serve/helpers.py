"""The serve tests drive the server with the same code as benchmarks/serve_load.py (one copy)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
ARTIFACTS = REPO / "test-artifacts" / "serve"


def load_bench():
    """benchmarks/serve_load.py as a module (the benchmarks folder is not a package)."""
    name = "scantalk_bench_serve_load"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / "serve_load.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module
