"""Small operators, configs and models (nn, trainer tests); no ../shared needed."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import torch

from scantalk.geometry.operators import compute_operators
from scantalk.nn.audio import AudioEncoderConfig, cnn_output_length
from scantalk.nn.diffusion_net import TorchOperators
from scantalk.nn.scantalk import ScanTalkConfig
from tests.support.meshes import icosphere

#: a tiny HuBERT (random weights): 2 layers of 32, 16-channel CNN with the standard kernels/strides
TINY_HUBERT = {
    "hidden_size": 32, "num_hidden_layers": 2, "num_attention_heads": 2, "intermediate_size": 64,
    "conv_dim": [16] * 7, "num_conv_pos_embeddings": 16, "num_conv_pos_embedding_groups": 2,
}


@functools.lru_cache(maxsize=4)
def sphere_surface(subdivisions: int = 2, k_eig: int = 32, radius: float = 0.1):
    """(vertices (V,3) f64, faces, SurfaceOperators) of an icosphere (V = 162 for 2 subdivisions)."""
    v, f = icosphere(subdivisions, radius)
    return v, f, compute_operators(v, f, k_eig=k_eig)


def sphere_ops(subdivisions: int = 2, k_eig: int = 32, dtype: torch.dtype = torch.float32) -> TorchOperators:
    """TorchOperators of the icosphere."""
    return TorchOperators.from_surface(sphere_surface(subdivisions, k_eig)[2], dtype=dtype)


def flame_ops_from_npz(path) -> TorchOperators:
    """TorchOperators from ../shared/parity/operators_FLAME_sample.npz (COO triplets, float32 as the reference)."""
    d = np.load(path)
    trip = lambda n: (d[n + "_rows"], d[n + "_cols"], d[n + "_vals"])  # noqa: E731
    return TorchOperators.from_arrays(d["mass"], d["evals"], d["evecs"], trip("gradX"), trip("gradY"))


def tiny_config(audio_kind: str = "hubert", temporal: str = "lstm", **changes) -> ScanTalkConfig:
    """A small ScanTalk (latent 16, width 16, 2 blocks, k 32) with a tiny random audio encoder."""
    if audio_kind == "hubert":
        audio = AudioEncoderConfig(kind="hubert", hf_config=dict(TINY_HUBERT))
    else:
        audio = AudioEncoderConfig(kind="mel", mel_dim=24)
    base = dict(latent=16, width=16, n_block=2, mlp_hidden=(16, 16), k_eig=32, audio=audio, temporal=temporal,
                temporal_layers=2, decoder_frame_chunk=4)
    base.update(changes)
    return ScanTalkConfig(**base)


def randomize_last_layer(model, scale: float = 1e-2, seed: int = 0) -> None:
    """Give decoder.last_lin non-zero weights (it starts at zero) so outputs move."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in (model.decoder.last_lin.weight, model.decoder.last_lin.bias):
            p.copy_(scale * torch.randn(p.shape, generator=g))
        for blk in (*model.encoder.blocks, *model.decoder.blocks):
            t = blk.diffusion.diffusion_time
            t.copy_(torch.exp(torch.empty(t.shape).uniform_(np.log(1e-4), np.log(1e-2), generator=g)))


def moving_mel_model():
    """A tiny random ScanTalk on mel features (seed 0) whose decoder moves the face (last layer ~N(0, 0.02))."""
    from scantalk.nn.scantalk import ScanTalk

    torch.manual_seed(0)
    model = ScanTalk(ScanTalkConfig(latent=8, width=8, n_block=1, mlp_hidden=(8,), k_eig=16, temporal_layers=1,
                                    audio=AudioEncoderConfig(kind="mel", mel_dim=16)))
    with torch.no_grad():
        model.decoder.last_lin.weight.normal_(0, 2e-2)
    return model


def reference_num_frames(num_samples: int, fps: float) -> int:
    """The published ScanTalk ``predict`` frame count, int(n50 / 50 * fps), to reproduce its golden vectors.

    scantalk itself uses one rule, :func:`scantalk.frames.num_frames` (round(seconds * fps)).
    """
    return int(cnn_output_length(num_samples) / 50.0 * fps)


def tiny_model_config() -> dict[str, object]:
    """A tiny random-init ScanTalk (mel encoder, width 8): trains in well under a second per epoch."""
    return {"latent": 8, "width": 8, "n_block": 2, "mlp_hidden": [8, 8], "k_eig": 16, "temporal_layers": 1,
            "audio": {"kind": "mel", "mel_dim": 16}}


def tiny_train_config(root: Path, info: dict[str, object], **train: object) -> dict[str, object]:
    """A config dict for the tiny dataset at ``root`` (``train`` entries override ``[train]``)."""
    return {
        "model": tiny_model_config(),
        "data": {"datasets": [{"kind": "generic", "root": str(root), "lip_mask": str(info["lip_mask"]),
                               "upper_mask": str(info["upper_mask"])}]},
        "optim": {"lr": 3e-3},
        "loss": {"mse": 1.0, "lip": 1.0, "velocity": 1.0},
        "train": {"epochs": 2, "progress": False, "seed": 3, **train},
    }
