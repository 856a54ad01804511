"""Whisper's log-mel front end (also the ``mel`` encoder's) and the ``mel`` encoder family."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from scantalk.nn.audio.base import AudioEncoder
from scantalk.nn.audio.config import AudioEncoderConfig
from scantalk.nn.audio.mel_filters import mel_filter_bank

__all__ = ["MelConvEncoder", "log_mel_spectrogram", "mel_filter_bank"]


def log_mel_spectrogram(waveform: torch.Tensor, n_mels: int = 80, n_fft: int = 400, hop: int = 160) -> torch.Tensor:
    """Whisper's log-mel: |STFT|^2 (Hann 400, hop 160, centred, reflect) -> mel -> log10 -> clamp -> scale.

    Args:
        waveform: (B, N) float32 at 16 kHz, N >= 400.

    Returns:
        (B, n_mels, N // hop) float32: ``(max(log10(max(mel, 1e-10)), max_utt - 8) + 4) / 4`` where
        ``max_utt`` is the maximum over each item's whole spectrogram (the last STFT frame is
        dropped, as Whisper does).
    """
    window = torch.hann_window(n_fft, device=waveform.device, dtype=waveform.dtype)
    stft = torch.stft(waveform, n_fft, hop, window=window, center=True, pad_mode="reflect", return_complex=True)
    power = (stft[..., :-1].abs() ** 2).contiguous()  # (B, n_freq, N // hop)
    filters = torch.from_numpy(np.array(mel_filter_bank(n_mels, n_fft))).to(waveform.device, waveform.dtype)
    mel = filters @ power
    logm = torch.clamp(mel, min=1e-10).log10()
    peak = logm.amax(dim=(1, 2), keepdim=True)
    logm = torch.maximum(logm, peak - 8.0)
    return (logm + 4.0) / 4.0



class MelConvEncoder(AudioEncoder):
    """Log-mel (80 bins, 100 Hz) -> Conv1d(80, D, 3) -> GELU -> Conv1d(D, D, 3, stride 2) -> GELU
    -> Conv1d(D, D, 3) -> GELU, giving D-dim frames at 50 Hz; no pretrained weights."""

    def __init__(self, audio_config: AudioEncoderConfig, n_mels: int = 80) -> None:
        super().__init__()
        self.audio_config = audio_config
        d = audio_config.mel_dim
        self.n_mels = n_mels
        self.convs = nn.Sequential(
            nn.Conv1d(n_mels, d, 3, padding=1), nn.GELU(),
            nn.Conv1d(d, d, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv1d(d, d, 3, padding=1), nn.GELU(),
        )
        self._apply_freeze()

    @property
    def output_dim(self) -> int:
        return int(self.audio_config.mel_dim)

    def frame_features(self, waveform: torch.Tensor) -> torch.Tensor:
        """(B, D, ceil((N // 160) / 2)) frames at 50 Hz."""
        return self.convs(log_mel_spectrogram(waveform, n_mels=self.n_mels))

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        return frames.transpose(1, 2)
