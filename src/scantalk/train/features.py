"""Frozen-encoder mode: audio features computed once per sequence and cached on disk.

With the audio encoder frozen, its output for a given sentence never changes, so training
only needs it once: :class:`FeatureCache` runs the encoder under ``no_grad`` in eval mode
and stores the (T, D) float32 features as safetensors, keyed by

* the SHA-256 of the 16 kHz waveform's float32 bytes,
* a fingerprint of the encoder: its config and the SHA-256 of all its weights (so a
  random-init encoder with another seed, or other pretrained weights, never hits), and
* the number of output frames T (the features are resampled to the mesh frame rate).

Writes are atomic (temporary file in the same folder + ``os.replace``), so concurrent
workers or DDP ranks, and a kill mid-write, never leave a truncated entry; an unreadable
or mismatched entry is recomputed.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from scantalk.atomic import atomic_path

__all__ = ["FeatureCache", "encoder_fingerprint", "waveform_hash", "run_frozen_encoder"]

log = logging.getLogger(__name__)

_FORMAT = "scantalk-audio-features-1"


def waveform_hash(waveform: np.ndarray | torch.Tensor) -> str:
    """SHA-256 hex digest of a (N,) waveform's float32 little-endian bytes."""
    if isinstance(waveform, torch.Tensor):
        waveform = waveform.detach().cpu().numpy()
    arr = np.ascontiguousarray(np.asarray(waveform, dtype="<f4").reshape(-1))
    return hashlib.sha256(arr.tobytes()).hexdigest()


def _config_json(config: Any) -> str:
    if config is None:
        return "null"
    if hasattr(config, "to_dict"):
        config = config.to_dict()
    elif hasattr(config, "__dataclass_fields__"):
        import dataclasses

        config = dataclasses.asdict(config)
    return json.dumps(config, sort_keys=True, default=str)


def encoder_fingerprint(encoder: torch.nn.Module, config: Any = None) -> str:
    """SHA-256 hex digest of an encoder's config and of every parameter and buffer.

    Args:
        encoder: the (frozen) audio encoder.
        config: its config (a dataclass, an object with ``to_dict()``, or JSON data).
    """
    h = hashlib.sha256()
    h.update(_config_json(config).encode())
    h.update(type(encoder).__qualname__.encode())
    for name, tensor in sorted(encoder.state_dict().items()):
        t = tensor.detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(str(t.dtype).encode())
        if t.numel():
            h.update(t.view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def run_frozen_encoder(encoder: torch.nn.Module, waveform: np.ndarray | torch.Tensor, num_frames: int, device: torch.device) -> torch.Tensor:
    """Run the encoder once without gradients: (N,) waveform -> (T, D) float32 CPU features.

    Uses ``scantalk.nn.audio.extract_features`` when it exists (the encoder layer's own
    frozen-precompute entry point), else the encoder's ``forward(waveform (1, N), T)``.
    """
    wav = torch.as_tensor(np.asarray(waveform, dtype=np.float32)).reshape(1, -1).to(device)
    was_training = encoder.training
    encoder.eval()
    try:
        with torch.no_grad():
            try:
                from scantalk.nn.audio import extract_features
            except ImportError:  # pragma: no cover - the nn layer is always present in a release
                extract_features = None
            if extract_features is not None:
                feats = extract_features(encoder, wav, num_frames)
            else:  # pragma: no cover
                feats = encoder(wav, num_frames)
    finally:
        encoder.train(was_training)
    feats = torch.as_tensor(feats)
    if feats.dim() == 3:
        feats = feats[0]
    if feats.dim() != 2 or feats.shape[0] != num_frames:
        raise RuntimeError(f"audio encoder returned features of shape {tuple(feats.shape)}, expected ({num_frames}, D)")
    return feats.detach().to("cpu", torch.float32).contiguous()


class FeatureCache:
    """On-disk cache of frozen audio-encoder features.

    Args:
        directory: cache folder (created); entries live in ``directory/<fingerprint[:16]>/``.
        encoder: the frozen audio encoder.
        config: the encoder's config (part of the key and stored in the entries' metadata).
        device: where the encoder runs.
    """

    def __init__(self, directory: str | Path, encoder: torch.nn.Module, config: Any = None, device: torch.device | str = "cpu") -> None:
        self.encoder = encoder
        self.device = torch.device(device)
        self.fingerprint = encoder_fingerprint(encoder, config)
        self.directory = Path(directory) / self.fingerprint[:16]
        self.directory.mkdir(parents=True, exist_ok=True)
        self._config_json = _config_json(config)
        self.hits = 0
        self.misses = 0

    def path_for(self, audio_sha: str, num_frames: int) -> Path:
        """The cache file of one (waveform, T) pair."""
        return self.directory / f"{audio_sha[:40]}_T{int(num_frames)}.safetensors"

    def _read(self, path: Path, audio_sha: str, num_frames: int) -> torch.Tensor | None:
        if not path.is_file():
            return None
        try:
            tensors = load_file(str(path))
            from safetensors import safe_open

            with safe_open(str(path), framework="pt") as fh:
                meta = fh.metadata() or {}
        except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
            log.warning("feature cache entry %s is unreadable (%s): recomputing", path, exc)
            return None
        feats = tensors.get("features")
        if (
            feats is None
            or meta.get("format") != _FORMAT
            or meta.get("audio_sha256") != audio_sha
            or meta.get("encoder_fingerprint") != self.fingerprint
            or feats.dim() != 2
            or feats.shape[0] != num_frames
        ):
            log.warning("feature cache entry %s does not match its key: recomputing", path)
            return None
        return feats

    def get(self, waveform: np.ndarray | torch.Tensor, num_frames: int) -> torch.Tensor:
        """The (T, D) float32 features of ``waveform`` resampled to ``num_frames`` frames.

        Computed with the frozen encoder on a miss and written atomically.
        """
        audio_sha = waveform_hash(waveform)
        path = self.path_for(audio_sha, num_frames)
        feats = self._read(path, audio_sha, num_frames)
        if feats is not None:
            self.hits += 1
            return feats
        self.misses += 1
        feats = run_frozen_encoder(self.encoder, waveform, num_frames, self.device)
        meta = {
            "format": _FORMAT,
            "audio_sha256": audio_sha,
            "encoder_fingerprint": self.fingerprint,
            "encoder_config": self._config_json,
            "num_frames": str(int(num_frames)),
        }
        with atomic_path(path, suffix=".safetensors") as tmp:
            save_file({"features": feats}, str(tmp), metadata=meta)
        return feats
