"""The interface of every audio encoder (:class:`AudioEncoder`)."""

from __future__ import annotations

from typing import ClassVar

import torch
from torch import nn

from scantalk.nn.audio.config import AudioEncoderConfig
from scantalk.nn.audio.frames import (
    check_inputs,
    interpolate_frames,
    normalize_waveform,
)

__all__ = ["AudioEncoder"]


class AudioEncoder(nn.Module):
    """Interface of every audio encoder: ``forward(waveform (B, N), num_frames) -> (B, T, D)``.

    Subclasses implement :meth:`frame_features` (native 50 Hz frames, (B, C, L)) and
    :meth:`encode_frames` ((B, C, T) resampled frames -> (B, T, D)).
    """

    audio_config: AudioEncoderConfig
    #: parameter-name prefixes of the convolutional front end (frozen by freeze="cnn")
    _cnn_prefixes: ClassVar[tuple[str, ...]] = ()

    @property
    def output_dim(self) -> int:
        """Feature width D of the output."""
        raise NotImplementedError

    def frame_features(self, waveform: torch.Tensor) -> torch.Tensor:
        """Native 50 Hz frames (B, C, L) of a validated, normalised (B, N) float32 waveform."""
        raise NotImplementedError

    def encode_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, C, T) frames at the mesh rate -> (B, T, D) features."""
        raise NotImplementedError

    def prepare_waveform(self, waveform: torch.Tensor, num_frames: int = 1) -> torch.Tensor:
        """Validate (AudioError on bad input), cast to the model's dtype/device and normalise if configured."""
        x = check_inputs(waveform, num_frames)
        p = next(iter(self.parameters()), None)
        x = x.to(device=p.device if p is not None else x.device, dtype=p.dtype if p is not None else torch.float32)
        if self.audio_config.resolved_normalize:
            x = normalize_waveform(x)
        return x

    def forward(self, waveform: torch.Tensor, num_frames: int) -> torch.Tensor:  # type: ignore[override]
        """Features at the mesh frame rate.

        Args:
            waveform: (B, N) float32 mono at 16 kHz, raw amplitude in [-1, 1], N >= 400.
            num_frames: T, the number of mesh frames (e.g. :func:`scantalk.frames.num_frames` or the number of
                ground-truth frames).

        Returns:
            (B, T, output_dim) float32.
        """
        x = self.prepare_waveform(waveform, num_frames)
        frames = self.frame_features(x)
        return self.encode_frames(interpolate_frames(frames, int(num_frames)))

    # -- freezing --------------------------------------------------------------------------------
    def _apply_freeze(self) -> None:
        mode = self.audio_config.freeze
        for name, p in self.named_parameters():
            if mode == "all" or (mode == "cnn" and name.startswith(self._cnn_prefixes)):
                p.requires_grad_(False)
        if mode == "all":
            super().train(False)

    def train(self, mode: bool = True) -> AudioEncoder:
        """As nn.Module.train, except that a fully frozen encoder (freeze="all") stays in eval mode."""
        return super().train(bool(mode) and self.audio_config.freeze != "all")

    def _cnn_is_frozen(self) -> bool:
        params = [p for n, p in self.named_parameters() if n.startswith(self._cnn_prefixes)]
        return bool(params) and not any(p.requires_grad for p in params)

    def architecture_config(self) -> AudioEncoderConfig:
        """The config that rebuilds this architecture offline (pretrained=None, full hf_config).

        Use it when saving a model: ``build_audio_encoder(enc.architecture_config())`` then
        ``load_state_dict(enc.state_dict())`` gives the same encoder without the hub.
        """
        return self.audio_config
