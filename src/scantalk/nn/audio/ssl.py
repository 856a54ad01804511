"""The transformers-based speech SSL encoders (HuBERT, wav2vec 2.0, WavLM) and their loading.

Imported on first use by :mod:`scantalk.nn.audio` (importing transformers' model code takes seconds);
use the names from there: ``from scantalk.nn.audio import HubertScanTalkEncoder``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import torch
from transformers import (
    HubertConfig,
    HubertModel,
    Wav2Vec2Config,
    Wav2Vec2Model,
    WavLMConfig,
    WavLMModel,
)

from scantalk.errors import ConfigError, ScanTalkError
from scantalk.nn.audio.base import AudioEncoder
from scantalk.nn.audio.config import AudioEncoderConfig
from scantalk.nn.audio.sources import local_dir, pretrained_failed

__all__ = [
    "HubertScanTalkEncoder",
    "Wav2Vec2ScanTalkEncoder",
    "WavLMScanTalkEncoder",
    "build_ssl_encoder",
]

# transformers config keys that describe a run, not an architecture (dropped from architecture_config)
_HF_META_KEYS = frozenset(
    {"transformers_version", "architectures", "_name_or_path", "model_type", "dtype", "torch_dtype",
     "id2label", "label2id", "return_dict", "output_hidden_states", "output_attentions"}
)
# transformers config keys that AudioEncoderConfig's train-mode fields control (SSL kinds)
_SSL_TRAIN_KEYS = frozenset(
    {"hidden_dropout", "attention_dropout", "activation_dropout", "feat_proj_dropout", "layerdrop",
     "mask_time_prob", "mask_time_length", "apply_spec_augment"}
)


class _SSLMixin:
    """ScanTalk's forward for the transformers speech SSL models (HuBERT, wav2vec 2.0, WavLM)."""

    _cnn_prefixes: ClassVar[tuple[str, ...]] = ("feature_extractor.",)

    def _finish_init(self, audio_config: AudioEncoderConfig) -> None:
        self.audio_config = audio_config
        self._apply_freeze()

    def _apply_freeze(self) -> None:
        AudioEncoder._apply_freeze(self)  # type: ignore[arg-type]
        if self.audio_config.freeze in ("cnn", "all"):
            self.feature_extractor._requires_grad = False  # transformers' flag (no grad-enabled input)

    @property
    def output_dim(self) -> int:
        cfg = self.config
        if getattr(cfg, "add_adapter", False) and getattr(cfg, "output_hidden_size", None):
            return int(cfg.output_hidden_size)
        return int(cfg.hidden_size)

    def frame_features(self, waveform: torch.Tensor) -> torch.Tensor:
        """CNN feature-extractor output (B, C, n50), n50 = :func:`cnn_output_length` (N)."""
        if self._cnn_is_frozen():
            with torch.no_grad():
                return self.feature_extractor(waveform)
        return self.feature_extractor(waveform)

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """Feature projection -> SpecAugment (training only) -> transformer encoder (no mask)."""
        hidden = self.feature_projection(frames.transpose(1, 2))
        if isinstance(hidden, tuple):  # wav2vec2 / WavLM also return the normed features
            hidden = hidden[0]
        if self.training and hidden.shape[1] >= int(self.config.mask_time_length):
            hidden = self._mask_hidden_states(hidden)
        out = self.encoder(hidden)[0]
        adapter = getattr(self, "adapter", None)
        if adapter is not None:
            out = adapter(out)
        return out

    def architecture_config(self) -> AudioEncoderConfig:
        hf = {k: v for k, v in self.config.to_dict().items() if k not in _HF_META_KEYS | _SSL_TRAIN_KEYS}
        return dataclasses.replace(self.audio_config, pretrained=None, hf_config=hf)


def _ssl_classes() -> dict[str, tuple[type, type]]:
    return {
        "hubert": (HubertConfig, HubertScanTalkEncoder),
        "wav2vec2": (Wav2Vec2Config, Wav2Vec2ScanTalkEncoder),
        "wavlm": (WavLMConfig, WavLMScanTalkEncoder),
    }


class HubertScanTalkEncoder(_SSLMixin, AudioEncoder, HubertModel):
    """``transformers.HubertModel`` with ScanTalk's forward (CNN -> interpolate -> projection -> encoder).

    Its parameters are HubertModel's, at the top level: state-dict keys are transformers'
    (``feature_extractor.conv_layers.0.conv.weight``, ``encoder.layers.0.attention.k_proj.weight``,
    ``encoder.pos_conv_embed.conv.parametrizations.weight.original0/1`` for the reference's
    ``weight_g/weight_v``, ...).
    """

    def __init__(self, config: Any, scantalk_audio_config: AudioEncoderConfig | None = None) -> None:
        HubertModel.__init__(self, config)
        self._finish_init(scantalk_audio_config or AudioEncoderConfig(kind="hubert"))


class Wav2Vec2ScanTalkEncoder(_SSLMixin, AudioEncoder, Wav2Vec2Model):
    """``transformers.Wav2Vec2Model`` with ScanTalk's forward (the paper's wav2vec 2.0 ablation)."""

    def __init__(self, config: Any, scantalk_audio_config: AudioEncoderConfig | None = None) -> None:
        Wav2Vec2Model.__init__(self, config)
        self._finish_init(scantalk_audio_config or AudioEncoderConfig(kind="wav2vec2"))


class WavLMScanTalkEncoder(_SSLMixin, AudioEncoder, WavLMModel):
    """``transformers.WavLMModel`` with ScanTalk's forward (the paper's WavLM ablation)."""

    def __init__(self, config: Any, scantalk_audio_config: AudioEncoderConfig | None = None) -> None:
        WavLMModel.__init__(self, config)
        self._finish_init(scantalk_audio_config or AudioEncoderConfig(kind="wavlm"))


def _ssl_overrides(cfg: AudioEncoderConfig) -> dict[str, Any]:
    return {
        "hidden_dropout": cfg.dropout,
        "attention_dropout": cfg.dropout,
        "activation_dropout": cfg.dropout,
        "feat_proj_dropout": cfg.dropout,
        "layerdrop": cfg.layerdrop,
        "mask_time_prob": cfg.mask_time_prob,
        "mask_time_length": cfg.mask_time_length,
        "apply_spec_augment": cfg.mask_time_prob > 0,
    }


def _build_ssl(cfg: AudioEncoderConfig) -> AudioEncoder:
    config_cls, enc_cls = _ssl_classes()[cfg.kind]
    overrides = {**_ssl_overrides(cfg), **cfg.hf_config}
    if cfg.pretrained is None:
        try:
            hf_cfg = config_cls(**overrides)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"invalid {cfg.kind} hf_config: {exc}") from exc
        return enc_cls(hf_cfg, cfg)
    local = local_dir(cfg.pretrained)
    source = str(local) if local is not None else cfg.pretrained
    try:
        enc = enc_cls.from_pretrained(source, scantalk_audio_config=cfg, **overrides)
    except ScanTalkError:
        raise
    except Exception as exc:  # any loader failure (missing files, bad safetensors, shape mismatch)
        raise pretrained_failed(cfg.kind, cfg.pretrained, exc, local) from exc
    return enc


def build_ssl_encoder(cfg: AudioEncoderConfig) -> AudioEncoder:
    """Build a transformers-based SSL encoder (kinds hubert, wav2vec2, wavlm)."""
    return _build_ssl(cfg)
