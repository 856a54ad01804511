"""Where the real material lives (``../shared``, or ``$SCANTALK_SHARED``) and how tests ask for it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]
SHARED = Path(os.environ.get("SCANTALK_SHARED", REPO_ROOT.parent / "shared"))


def shared_available() -> bool:
    """True when the shared folder is there (its MANIFEST.md or data/ present)."""
    return (SHARED / "data").is_dir() or (SHARED / "parity").is_dir()


def shared_path(relative: str) -> Path:
    """Path of a file under ../shared, or skip the test when it is not there."""
    path = SHARED / relative
    if not path.exists():
        pytest.skip(f"needs ../shared/{relative} (real test data, not part of the repository)")
    return path
