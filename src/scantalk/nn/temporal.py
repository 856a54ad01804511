"""Temporal modules over the per-frame audio latent: BiLSTM (ScanTalk's default), BiGRU, transformer, none.

Every module maps (B, T, D) -> (B, T, D) for any T >= 1 and is non-causal (it sees the whole
sequence, like the published bidirectional LSTM).

The BiLSTM is a subclass of :class:`torch.nn.LSTM` (input D, hidden D/2, bidirectional,
batch_first) whose ``forward`` returns only the output sequence, so that its parameter names are
exactly those of the reference (``weight_ih_l0``, ``weight_hh_l0_reverse``, ...); ScanTalk stores
it under the attribute ``lstm``.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from scantalk.errors import ConfigError

__all__ = ["TEMPORAL_KINDS", "BiGRU", "BiLSTM", "IdentityTemporal", "TransformerTemporal", "build_temporal"]

TEMPORAL_KINDS = ("lstm", "gru", "transformer", "none")


class BiLSTM(nn.LSTM):
    """Bidirectional LSTM (B, T, D) -> (B, T, D): hidden D/2 per direction, outputs [forward | backward]."""

    def __init__(self, dim: int, num_layers: int = 3, dropout: float = 0.0) -> None:
        if dim % 2:
            raise ConfigError(f"a bidirectional LSTM needs an even latent size, got {dim}")
        super().__init__(dim, dim // 2, num_layers=num_layers, batch_first=True, bidirectional=True,
                         dropout=dropout if num_layers > 1 else 0.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        """x (B, T, D) -> (B, T, D), zero initial state."""
        out, _ = super().forward(x)
        return out


class BiGRU(nn.GRU):
    """Bidirectional GRU (B, T, D) -> (B, T, D): hidden D/2 per direction."""

    def __init__(self, dim: int, num_layers: int = 3, dropout: float = 0.0) -> None:
        if dim % 2:
            raise ConfigError(f"a bidirectional GRU needs an even latent size, got {dim}")
        super().__init__(dim, dim // 2, num_layers=num_layers, batch_first=True, bidirectional=True,
                         dropout=dropout if num_layers > 1 else 0.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        """x (B, T, D) -> (B, T, D), zero initial state."""
        out, _ = super().forward(x)
        return out


def sinusoidal_positions(num_frames: int, dim: int, device: torch.device | None = None,
                         dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(T, D) sinusoidal position codes (Vaswani et al.), defined for any T; frame index as position."""
    pos = torch.arange(num_frames, device=device, dtype=torch.float64)[:, None]
    half = (dim + 1) // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, device=device, dtype=torch.float64) * 2.0 / dim)
    ang = pos * freq[None, :]
    pe = torch.zeros(num_frames, 2 * half, device=device, dtype=torch.float64)
    pe[:, 0::2] = torch.sin(ang)
    pe[:, 1::2] = torch.cos(ang)
    return pe[:, :dim].to(dtype)


class TransformerTemporal(nn.Module):
    """A small bidirectional transformer encoder (pre-LN) with sinusoidal positions, any length.

    Args:
        dim: model width D (must be divisible by ``num_heads``).
        num_layers: encoder layers; num_heads: attention heads (default: the largest of 4, 2, 1 dividing D).
        dropout: dropout inside the layers.
    """

    def __init__(self, dim: int, num_layers: int = 3, num_heads: int | None = None, dropout: float = 0.0) -> None:
        super().__init__()
        if num_heads is None:
            num_heads = next(h for h in (4, 2, 1) if dim % h == 0)
        if dim % num_heads:
            raise ConfigError(f"transformer width {dim} is not divisible by {num_heads} heads")
        layer = nn.TransformerEncoderLayer(dim, num_heads, dim_feedforward=2 * dim, dropout=dropout,
                                           batch_first=True, norm_first=True, activation="gelu")
        self.encoder = nn.TransformerEncoder(layer, num_layers=num_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, T, D) -> (B, T, D)."""
        pe = sinusoidal_positions(x.shape[1], self.dim, x.device, x.dtype)
        return self.norm(self.encoder(x + pe[None]))


class IdentityTemporal(nn.Identity):
    """No temporal module (the paper's ablation): (B, T, D) -> (B, T, D) unchanged."""


def build_temporal(kind: str, dim: int, num_layers: int = 3, *, dropout: float = 0.0) -> nn.Module:
    """The temporal module ``kind`` ("lstm" | "gru" | "transformer" | "none") for latent size ``dim``.

    Raises:
        ConfigError: unknown kind, non-positive sizes, odd ``dim`` for the bidirectional RNNs.
    """
    if dim < 1 or (kind != "none" and num_layers < 1):
        raise ConfigError(f"temporal module needs dim >= 1 and num_layers >= 1, got dim={dim}, num_layers={num_layers}")
    if not 0.0 <= dropout < 1.0:
        raise ConfigError(f"temporal dropout must be in [0, 1), got {dropout}")
    if kind == "lstm":
        return BiLSTM(dim, num_layers, dropout)
    if kind == "gru":
        return BiGRU(dim, num_layers, dropout)
    if kind == "transformer":
        return TransformerTemporal(dim, num_layers, dropout=dropout)
    if kind == "none":
        return IdentityTemporal()
    raise ConfigError(f"unknown temporal module {kind!r}; choose one of {', '.join(TEMPORAL_KINDS)}")
