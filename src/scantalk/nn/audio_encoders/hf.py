"""The transformers-based audio encoders (HuBERT, wav2vec 2.0, WavLM, Whisper) and their loading.

Imported lazily by :mod:`scantalk.nn.audio` (importing transformers' model code takes seconds);
use the names from there: ``from scantalk.nn.audio import HubertScanTalkEncoder``.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from transformers import HubertModel, Wav2Vec2Model, WavLMModel, WhisperConfig, WhisperModel
from transformers.models.whisper.modeling_whisper import WhisperEncoder

from scantalk.errors import CheckpointError, ConfigError, ScanTalkError
from scantalk.nn.audio import WHISPER_OFFLINE_NAMES, AudioEncoder, AudioEncoderConfig, log_mel_spectrogram

__all__ = [
    "HubertScanTalkEncoder",
    "Wav2Vec2ScanTalkEncoder",
    "WavLMScanTalkEncoder",
    "WhisperScanTalkEncoder",
    "build_hf_encoder",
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
    from transformers import HubertConfig, Wav2Vec2Config, WavLMConfig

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


class WhisperScanTalkEncoder(AudioEncoder, WhisperEncoder):
    """``transformers.WhisperEncoder`` on Whisper log-mel features, for audio of any length.

    The waveform is cut into windows of ``2 * max_source_positions * 160`` samples (30 s for
    Whisper's 1500 positions); each is zero-padded to the full window (Whisper only works on full
    windows), encoded, and only its valid output frames (``ceil(n / 320)`` for n real samples) are
    kept; the windows' frames are concatenated (50 Hz) and then resampled to the mesh rate.
    """

    _cnn_prefixes: ClassVar[tuple[str, ...]] = ("conv1.", "conv2.")
    #: windows encoded per batch (bounds the attention memory for long audio)
    window_batch: int = 4

    def __init__(self, config: Any, scantalk_audio_config: AudioEncoderConfig | None = None) -> None:
        WhisperEncoder.__init__(self, config)
        self.audio_config = scantalk_audio_config or AudioEncoderConfig(kind="whisper")
        self._apply_freeze()

    @property
    def output_dim(self) -> int:
        return int(self.config.d_model)

    @property
    def window_samples(self) -> int:
        """Samples per Whisper window (480,000 = 30 s for 1500 positions)."""
        return 2 * int(self.config.max_source_positions) * 160

    def frame_features(self, waveform: torch.Tensor) -> torch.Tensor:
        """Whisper encoder output at 50 Hz, (B, D, ceil(N / 320))."""
        b, n = waveform.shape
        win = self.window_samples
        n_win = -(-n // win)
        padded = F.pad(waveform, (0, n_win * win - n)).reshape(b * n_win, win)
        outs = []
        for start in range(0, b * n_win, self.window_batch):
            mel = log_mel_spectrogram(padded[start : start + self.window_batch], n_mels=int(self.config.num_mel_bins))
            outs.append(WhisperEncoder.forward(self, mel).last_hidden_state)
        hidden = torch.cat(outs, dim=0)  # (B * n_win, P, D)
        hidden = hidden.reshape(b, n_win * hidden.shape[1], hidden.shape[2])
        valid = -(-n // 320)
        return hidden[:, :valid].transpose(1, 2)

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        return frames.transpose(1, 2)

    def architecture_config(self) -> AudioEncoderConfig:
        hf = {k: v for k, v in self.config.to_dict().items() if k not in _HF_META_KEYS}
        return dataclasses.replace(self.audio_config, pretrained=None, hf_config=hf)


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


def _local_dir(source: str) -> Path | None:
    """The local directory ``source`` names, None for a hub id; CheckpointError for a missing path."""
    p = Path(source).expanduser()
    if p.exists():
        if not p.is_dir():
            raise CheckpointError(f"{p}: pretrained audio weights must be a directory (save_pretrained output), not a file")
        return p
    if source.startswith(("/", ".", "~")) or os.sep + os.sep in source or source.count("/") > 1 or "\\" in source:
        raise CheckpointError(f"{p}: pretrained audio model directory not found")
    return None


def _pretrained_failed(kind: str, source: str, exc: Exception, local: Path | None) -> CheckpointError:
    if local is not None:
        return CheckpointError(f"{local}: could not load the pretrained {kind} model from this directory: {exc}")
    return CheckpointError(
        f"could not load the pretrained {kind} model {source!r}: {exc}\n"
        f"Hub models need internet access (or the Hugging Face cache). On a connected machine run e.g. "
        f"`python -c \"from transformers import AutoModel; AutoModel.from_pretrained('{source}').save_pretrained('DIR')\"` "
        f"(or `huggingface-cli download {source} --local-dir DIR`), copy DIR here and pass it as "
        f"pretrained='DIR' (a local directory)."
    )


def _build_ssl(cfg: AudioEncoderConfig) -> AudioEncoder:
    config_cls, enc_cls = _ssl_classes()[cfg.kind]
    overrides = {**_ssl_overrides(cfg), **cfg.hf_config}
    if cfg.pretrained is None:
        try:
            hf_cfg = config_cls(**overrides)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"invalid {cfg.kind} hf_config: {exc}") from exc
        return enc_cls(hf_cfg, cfg)
    local = _local_dir(cfg.pretrained)
    source = str(local) if local is not None else cfg.pretrained
    try:
        enc = enc_cls.from_pretrained(source, scantalk_audio_config=cfg, **overrides)
    except ScanTalkError:
        raise
    except Exception as exc:  # any loader failure (missing files, bad safetensors, shape mismatch)
        raise _pretrained_failed(cfg.kind, cfg.pretrained, exc, local) from exc
    return enc


def build_hf_encoder(cfg: AudioEncoderConfig) -> AudioEncoder:
    """Build a transformers-based encoder (kinds hubert, wav2vec2, wavlm, whisper)."""
    if cfg.kind == "whisper":
        return _build_whisper(cfg)
    return _build_ssl(cfg)


def _build_whisper(cfg: AudioEncoderConfig) -> AudioEncoder:
    src = cfg.pretrained
    if src is None:
        try:
            hf_cfg = WhisperConfig(**cfg.hf_config)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"invalid whisper hf_config: {exc}") from exc
        return WhisperScanTalkEncoder(hf_cfg, cfg)
    from scantalk.nn import whisper_ct2

    ct2_dir: Path | None = None
    if src in WHISPER_OFFLINE_NAMES:
        ct2_dir = whisper_ct2.default_whisper_model_dir()
        local = None
    else:
        local = _local_dir(src)
        if local is not None and (local / "model.bin").is_file():
            ct2_dir = local
    if ct2_dir is not None:
        conf, state = whisper_ct2.load_whisper_encoder_weights(ct2_dir)
        hf_cfg = WhisperConfig(**{**conf, **cfg.hf_config})
        enc = WhisperScanTalkEncoder(hf_cfg, cfg)
        try:
            enc.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            raise CheckpointError(f"{ct2_dir}: converted Whisper weights do not fit the WhisperEncoder: {exc}") from exc
        return enc
    source = str(local) if local is not None else src
    try:
        from transformers import AutoConfig

        conf = AutoConfig.from_pretrained(source, **cfg.hf_config)
        archs = list(getattr(conf, "architectures", None) or [])
        if any(a.startswith("Whisper") and a != WhisperScanTalkEncoder.__name__ and a != "WhisperEncoder" for a in archs):
            full = WhisperModel.from_pretrained(source, **cfg.hf_config)  # full Whisper checkpoint: take its encoder
            enc = WhisperScanTalkEncoder(full.config, cfg)
            enc.load_state_dict(full.encoder.state_dict())
            return enc
        enc = WhisperScanTalkEncoder.from_pretrained(source, scantalk_audio_config=cfg, **cfg.hf_config)
    except ScanTalkError:
        raise
    except Exception as exc:  # any loader failure (missing files, bad safetensors, shape mismatch)
        raise _pretrained_failed("whisper", src, exc, local) from exc
    return enc
