"""One training step's forward (what DDP wraps), devices and per-step seeding."""

from __future__ import annotations

import hashlib
import random
from typing import Any

import numpy as np
import torch
from torch.utils.checkpoint import checkpoint

from scantalk.errors import ConfigError
from scantalk.train.distributed import DistInfo

__all__ = ["StepModule", "param_groups", "select_device", "seed_everything", "step_seed"]


def param_groups(model: torch.nn.Module, scale: dict[str, float]) -> list[dict]:
    """The optimiser's parameter groups: the trainable parameters of the modules named in ``scale``
    (``optim.lr_scale``) in a group each with its ``lr_scale``, the rest in the first group (scale 1);
    a single group when ``scale`` is empty, as before the option existed (so old runs resume)."""
    children = dict(model.named_children())
    unknown = sorted(set(scale) - set(children))
    if unknown:
        raise ConfigError(f"optim.lr_scale: {unknown} are not modules of the model; it has {sorted(children)}")
    scaled = {id(p): name for name in scale for p in children[name].parameters()}
    groups = [{"params": [p for p in model.parameters() if p.requires_grad and id(p) not in scaled], "lr_scale": 1.0}]
    for name in scale:
        groups.append({"params": [p for p in children[name].parameters() if p.requires_grad],
                       "lr_scale": float(scale[name])})
    return [g for g in groups if g["params"]]


def select_device(name: str, info: DistInfo | None = None) -> torch.device:
    """``auto`` -> ``cuda:LOCAL_RANK`` when CUDA is available, else ``cpu``."""
    local = 0 if info is None else info.local_rank
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError("train.device = 'cuda' but no CUDA device is available")
        return torch.device("cuda", local % max(torch.cuda.device_count(), 1))
    return torch.device(name)


def seed_everything(seed: int) -> None:
    """Seed python's ``random``, numpy's global generator and torch (CPU and CUDA)."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


def step_seed(seed: int, rank: int, micro_step: int) -> int:
    """A seed for one micro-step, independent of history (makes resume reproducible)."""
    h = hashlib.sha256(f"{seed}/{rank}/{micro_step}".encode()).digest()
    return int.from_bytes(h[:7], "little")


class StepModule(torch.nn.Module):
    """One training forward: neutral mesh + audio (or frozen features) -> vertices (T, V, 3).

    Wrapping this module (rather than calling the model's pieces directly) keeps DDP's
    gradient synchronisation working in every mode. ``frame_chunk > 0`` decodes the frames
    in chunks under activation checkpointing (same result, bounded activation memory).
    """

    def __init__(self, model: torch.nn.Module, frame_chunk: int = 0) -> None:
        super().__init__()
        self.model = model
        self.frame_chunk = int(frame_chunk)

    def forward(
        self,
        template: torch.Tensor,
        ops: Any,
        num_frames: int,
        waveform: torch.Tensor | None = None,
        features: torch.Tensor | None = None,
        frame_window: tuple[int, int] | None = None,
    ) -> torch.Tensor:
        """``template`` (V, 3), ``waveform`` (N,) or ``features`` (T, D) -> vertices (T, V, 3).

        ``frame_window = (a, b)`` decodes only frames a..b-1 (after the temporal module has
        seen every frame) and returns (b - a, V, 3).
        """
        model = self.model
        if features is not None:
            latent = model.audio_latent_from_features(features.unsqueeze(0))[0]
        else:
            latent = model.encode_audio(waveform.unsqueeze(0), num_frames)[0]
        if frame_window is not None:
            latent = latent[frame_window[0] : frame_window[1]]
        geometry = model.encode_mesh(template, ops)
        if self.frame_chunk and latent.shape[0] > self.frame_chunk and torch.is_grad_enabled():
            pieces = []
            for s in range(0, latent.shape[0], self.frame_chunk):
                pieces.append(
                    checkpoint(model.decode, geometry, latent[s : s + self.frame_chunk], ops, use_reentrant=False)
                )
            displacement = torch.cat(pieces, dim=0)
        else:
            displacement = model.decode(geometry, latent, ops)
        return template.unsqueeze(0) + displacement
