"""Where pretrained audio weights come from: local directories versus hub ids, and the error that
says how to get hub weights offline (no transformers import)."""

from __future__ import annotations

import os
from pathlib import Path

from scantalk.errors import CheckpointError

__all__ = ["local_dir", "pretrained_failed"]


def local_dir(source: str) -> Path | None:
    """The local directory ``source`` names, None for a hub id; CheckpointError for a missing path."""
    p = Path(source).expanduser()
    if p.exists():
        if not p.is_dir():
            raise CheckpointError(f"{p}: pretrained audio weights must be a directory (save_pretrained output), not a file")
        return p
    if source.startswith(("/", ".", "~")) or os.sep + os.sep in source or source.count("/") > 1 or "\\" in source:
        raise CheckpointError(f"{p}: pretrained audio model directory not found")
    return None


def pretrained_failed(kind: str, source: str, exc: Exception, local: Path | None) -> CheckpointError:
    """The error for weights that failed to load: the directory's problem, or how to fetch a hub id offline."""
    if local is not None:
        return CheckpointError(f"{local}: could not load the pretrained {kind} model from this directory: {exc}")
    return CheckpointError(
        f"could not load the pretrained {kind} model {source!r}: {exc}\n"
        f"Hub models need internet access (or the Hugging Face cache). On a connected machine run e.g. "
        f"`python -c \"from transformers import AutoModel; AutoModel.from_pretrained('{source}').save_pretrained('DIR')\"` "
        f"(or `huggingface-cli download {source} --local-dir DIR`), copy DIR here and pass it as "
        f"pretrained='DIR' (a local directory)."
    )
