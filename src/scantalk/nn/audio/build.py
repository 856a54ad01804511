"""Building an encoder from its config, and frozen feature extraction."""

from __future__ import annotations

import numpy as np
import torch

from scantalk.errors import ConfigError
from scantalk.nn.audio.base import AudioEncoder
from scantalk.nn.audio.config import AudioEncoderConfig
from scantalk.nn.audio.mel import MelConvEncoder
from scantalk.nn.audio.whisper import build_whisper_encoder

__all__ = ["build_audio_encoder", "extract_features"]


def build_audio_encoder(cfg: AudioEncoderConfig) -> AudioEncoder:
    """Build the encoder ``cfg`` describes (in train mode, frozen parts as ``cfg.freeze``).

    Raises:
        ConfigError: invalid hf_config.
        CheckpointError: pretrained weights that cannot be found or loaded (hub ids need internet:
            the message says how to download them and pass a local directory instead).
    """
    if not isinstance(cfg, AudioEncoderConfig):
        raise ConfigError(f"build_audio_encoder needs an AudioEncoderConfig, got {type(cfg).__name__}")
    if cfg.kind == "mel":
        enc: AudioEncoder = MelConvEncoder(cfg)
    elif cfg.kind == "whisper":
        enc = build_whisper_encoder(cfg)
    else:  # transformers' model code takes seconds to import: only for the SSL kinds
        from scantalk.nn.audio.ssl import build_ssl_encoder

        enc = build_ssl_encoder(cfg)
    # from_pretrained may replace the parameters (dropping requires_grad) and returns eval mode:
    # apply the freeze policy again and hand back a module in train mode, as nn.Module would.
    enc._apply_freeze()
    enc.train()
    return enc


def extract_features(
    encoder: AudioEncoder, waveform: torch.Tensor | np.ndarray, num_frames: int
) -> torch.Tensor:
    """Features of a frozen encoder, for precomputing: eval mode, no autograd.

    Args:
        encoder: any :class:`AudioEncoder` (its train/eval mode is restored afterwards).
        waveform: (B, N) or (N,) float audio at 16 kHz (1-D is treated as B = 1).
        num_frames: T.

    Returns:
        (B, T, D) float32 tensor (detached).
    """
    if isinstance(waveform, np.ndarray):
        waveform = torch.from_numpy(np.ascontiguousarray(waveform))
    if isinstance(waveform, torch.Tensor) and waveform.ndim == 1:
        waveform = waveform[None]
    was_training = encoder.training
    encoder.eval()
    try:
        with torch.no_grad():
            return encoder(waveform, num_frames).detach()
    finally:
        encoder.train(was_training)
