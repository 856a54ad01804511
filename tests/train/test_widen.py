"""scantalk.train.widen: a wider speech path that starts from the trained model's function."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from scantalk.errors import ConfigError
from scantalk.nn.audio import AudioEncoderConfig
from scantalk.nn.scantalk import ScanTalk, ScanTalkConfig
from scantalk.train.widen import widen_speech_path

WHISPER = {"d_model": 32, "encoder_layers": 1, "encoder_attention_heads": 2, "encoder_ffn_dim": 32,
           "num_mel_bins": 80, "max_source_positions": 50}


def _model(temporal_width: int = 0, seed: int = 0) -> ScanTalk:
    torch.manual_seed(seed)
    cfg = ScanTalkConfig(latent=8, width=8, n_block=1, mlp_hidden=(8,), k_eig=8, temporal_layers=2,
                         temporal_width=temporal_width,
                         audio=AudioEncoderConfig(kind="whisper", hf_config=WHISPER, freeze="all"))
    return ScanTalk(cfg).eval()


def test_the_wider_model_starts_from_the_trained_function_and_its_new_units_learn():
    source = _model(0)
    feats = torch.randn(2, 13, 32)
    with torch.no_grad():
        ref = source.audio_latent_from_features(feats)
    exact = widen_speech_path(source, _model(24, seed=1), noise_std=0.0)
    assert exact.lstm.hidden_size == 12 and exact.temporal_projection is not None
    with torch.no_grad():
        torch.testing.assert_close(exact.audio_latent_from_features(feats), ref, rtol=0, atol=1e-6)
    for name, p in source.state_dict().items():  # geometry encoder and decoder copied
        if name.startswith(("encoder.", "decoder.")):
            assert torch.equal(exact.state_dict()[name], p)

    gen = torch.Generator().manual_seed(0)
    noisy = widen_speech_path(source, _model(24, seed=1), noise_std=0.01, generator=gen).train()
    out = noisy.audio_latent_from_features(feats)
    assert float((out.detach() - ref).abs().max()) < 0.05 * float(ref.abs().max())  # nearly the trained function
    out.square().sum().backward()
    grad = noisy.lstm.weight_ih_l1.grad
    new_rows = torch.cat([g * 12 + torch.arange(4, 12) for g in range(4)])  # the units beyond the trained 4
    assert float(grad[new_rows].abs().max()) > 0  # not dead: they receive gradient


def test_widening_refuses_what_it_cannot_embed():
    with pytest.raises(ConfigError, match="below"):
        widen_speech_path(_model(24), _model(0))
    source = _model(0)
    other = ScanTalk(dataclasses.replace(source.config, temporal_layers=3, temporal_width=24))
    with pytest.raises(ConfigError, match="layer count"):
        widen_speech_path(source, other)
    with pytest.raises(ConfigError, match="temporal_width"):
        ScanTalkConfig(temporal_width=-2)
