"""Shared test helpers.

Tests that need the real material in ``../shared`` (meshes, audio, golden vectors) use
the ``shared_file`` fixture, which skips with a clear reason when it is absent. The core
suite must pass without it, on fixtures the project generates itself.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import icosphere

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SCANTALK_SHARED", REPO_ROOT.parent / "shared"))

# Operator tests must not share a cache with the user's real cache.
os.environ.setdefault("SCANTALK_CACHE_DIR", str(REPO_ROOT / ".pytest_cache" / "scantalk-operators"))


def shared_path(relative: str) -> Path:
    """Path of a file under ../shared, or skip the test when it is not there."""
    path = SHARED / relative
    if not path.exists():
        pytest.skip(f"needs ../shared/{relative} (real test data, not part of the repository)")
    return path


@pytest.fixture
def shared_file():
    """``shared_file('data/meshes/flame/FLAME_sample.ply')`` -> Path, or skip."""
    return shared_path


@pytest.fixture
def sphere() -> tuple[np.ndarray, np.ndarray]:
    """A 642-vertex closed sphere of radius 0.1 m."""
    return icosphere(3, 0.1)
