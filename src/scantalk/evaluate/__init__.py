"""Evaluation: the field's metrics (LVE, MVE, FDD and their mm variants) and reports."""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["compute_metrics"]


def __getattr__(name: str) -> Any:
    if name == "compute_metrics":
        return importlib.import_module("scantalk.evaluate.metrics").compute_metrics
    raise AttributeError(f"module 'scantalk.evaluate' has no attribute {name!r}")
