"""Temporal modules: shapes, reference LSTM names, non-causality, training on a tiny problem."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from scantalk.errors import ConfigError
from scantalk.nn.temporal import (
    TEMPORAL_KINDS,
    BiLSTM,
    build_temporal,
    sinusoidal_positions,
)


@pytest.mark.parametrize("kind", TEMPORAL_KINDS)
@pytest.mark.parametrize("frames", [1, 9])
def test_shapes_any_length(kind, frames):
    m = build_temporal(kind, 16, 2).eval()
    x = torch.randn(3, frames, 16)
    y = m(x)
    assert y.shape == (3, frames, 16)
    assert torch.isfinite(y).all()


def test_bilstm_is_a_plain_lstm_with_reference_names():
    m = build_temporal("lstm", 32, 3)
    assert isinstance(m, nn.LSTM) and isinstance(m, BiLSTM)
    assert m.hidden_size == 16 and m.bidirectional and m.batch_first and m.num_layers == 3
    ref = nn.LSTM(32, 16, num_layers=3, batch_first=True, bidirectional=True)
    assert {k: v.shape for k, v in m.state_dict().items()} == {k: v.shape for k, v in ref.state_dict().items()}
    assert "weight_hh_l2_reverse" in m.state_dict()
    ref.load_state_dict(m.state_dict())
    x = torch.randn(2, 5, 32)
    torch.testing.assert_close(m(x), ref(x)[0])


@pytest.mark.parametrize("kind", ["lstm", "gru", "transformer"])
def test_non_causal(kind):
    """The first output frame depends on the last input frame (the model sees the whole sentence)."""
    torch.manual_seed(0)
    m = build_temporal(kind, 8, 2).eval()
    x = torch.randn(1, 6, 8)
    x2 = x.clone()
    x2[0, -1] += torch.randn(8)  # not a constant shift: LayerNorm would remove that
    assert (m(x)[0, 0] - m(x2)[0, 0]).abs().max() > 1e-6


def test_identity_is_identity():
    x = torch.randn(2, 4, 8)
    assert torch.equal(build_temporal("none", 8, 3)(x), x)


def test_transformer_positions_distinguish_frames():
    pe = sinusoidal_positions(1000, 16)
    assert pe.shape == (1000, 16)
    assert torch.cdist(pe[:50], pe[:50]).add(torch.eye(50)).min() > 1e-3  # all positions distinct
    m = build_temporal("transformer", 16, 1).eval()
    y = m(torch.zeros(1, 5, 16))  # identical inputs -> outputs differ by position only
    assert (y[0, 0] - y[0, 1]).abs().max() > 1e-4


def test_bad_configs():
    with pytest.raises(ConfigError, match="even"):
        build_temporal("lstm", 15, 2)
    with pytest.raises(ConfigError, match="unknown"):
        build_temporal("mamba", 16, 2)
    with pytest.raises(ConfigError):
        build_temporal("gru", 16, 0)
    with pytest.raises(ConfigError):
        build_temporal("transformer", 16, 2, dropout=1.5)


@pytest.mark.parametrize("kind", TEMPORAL_KINDS)
def test_each_kind_learns_a_tiny_sequence_task(kind):
    """y[t] = x[t-1] - x[t+1] (needs past and future context); a few Adam steps must reduce the loss."""
    torch.manual_seed(1)
    dim = 8
    x = torch.randn(4, 12, dim)
    target = torch.zeros_like(x)
    target[:, 1:-1] = x[:, :-2] - x[:, 2:]
    model = nn.Sequential(nn.Linear(dim, dim), build_temporal(kind, dim, 2), nn.Linear(dim, dim))
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(40):
        opt.zero_grad()
        loss = (model(x) - target).square().mean()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert losses[-1] < 0.8 * losses[0], (kind, losses[0], losses[-1])
