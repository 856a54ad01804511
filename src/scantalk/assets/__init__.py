"""Files shipped inside the package: the embedded default model."""

from __future__ import annotations

from pathlib import Path

from scantalk.errors import CheckpointError

ASSETS = Path(__file__).resolve().parent


def default_model_path() -> Path:
    """The directory of the embedded default model (config.json + model.safetensors + README.md)."""
    path = ASSETS / "default_model"
    if not (path / "config.json").is_file() or not (path / "model.safetensors").is_file():
        raise CheckpointError(
            f"the embedded default model is missing from {path}; reinstall scantalk, or pass --model"
        )
    return path
