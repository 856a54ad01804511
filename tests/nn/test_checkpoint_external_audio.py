"""Checkpoints that leave a frozen, offline-available audio encoder out (the shipped default model)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from scantalk.errors import CheckpointError
from scantalk.nn.audio import AudioEncoderConfig
from scantalk.nn.checkpoint import load_model, save_checkpoint
from scantalk.nn.scantalk import ScanTalk, ScanTalkConfig


def _small(audio: AudioEncoderConfig) -> ScanTalk:
    torch.manual_seed(0)
    model = ScanTalk(ScanTalkConfig(latent=8, width=8, n_block=1, mlp_hidden=(8,), k_eig=8, temporal_layers=1,
                                    audio=audio))
    with torch.no_grad():
        model.audio_embedding.weight.normal_()
    return model.eval()


def test_frozen_whisper_is_left_out_and_rebuilt_on_load(tmp_path):
    model = _small(AudioEncoderConfig(kind="whisper", pretrained="tiny.en", freeze="all"))
    full = save_checkpoint(model, tmp_path / "full")
    lean = save_checkpoint(model, tmp_path / "lean", include_audio_encoder=False)
    assert (lean / "model.safetensors").stat().st_size < 0.05 * (full / "model.safetensors").stat().st_size
    doc = json.loads((lean / "config.json").read_text())
    assert doc["audio_weights"] == "pretrained" and doc["model"]["audio"]["pretrained"] == "tiny.en"
    back = load_model(lean)
    wave = torch.from_numpy(np.random.default_rng(0).normal(0, 0.1, 16000).astype(np.float32))[None]
    with torch.no_grad():
        np.testing.assert_allclose(back.encode_audio(wave, 30).numpy(), model.encode_audio(wave, 30).numpy(),
                                   atol=1e-6)
    for k, v in model.state_dict().items():
        torch.testing.assert_close(back.state_dict()[k], v)


def test_only_frozen_pretrained_encoders_may_be_left_out(tmp_path):
    model = _small(AudioEncoderConfig(kind="mel", mel_dim=8))
    with pytest.raises(CheckpointError, match="freeze='all'"):
        save_checkpoint(model, tmp_path / "x", include_audio_encoder=False)
