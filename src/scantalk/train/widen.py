"""Warm starts: a trained ScanTalk's BiLSTM embedded in a wider one, and the init_from architecture check.

:func:`widen_speech_path` copies a trained model into one whose audio embedding and BiLSTM are wider
(``ScanTalkConfig.temporal_width``) so that the wider model starts from (nearly) the trained model's
function instead of from scratch ("Net2WiderNet", Chen et al., ICLR 2016):

- the trained units keep their weights, in the first rows and columns of each gate block;
- the new units start with small random weights: an LSTM unit with all-zero weights outputs exactly 0
  and receives no gradient, so exact zeros would stay dead;
- ``temporal_projection`` maps the trained units to the latent with an identity and the new ones with
  small random weights.

With ``noise_std = 0`` the wider model computes exactly the trained model's latents (tested).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from scantalk.errors import ConfigError
from scantalk.nn.scantalk import ScanTalk

__all__ = ["check_init_architecture", "widen_speech_path"]


def _gate_rows(hidden_old: int, hidden_new: int) -> torch.Tensor:
    """Indices of the trained units' rows in a (4 x hidden_new) gate matrix (gates i, f, g, o)."""
    return torch.cat([g * hidden_new + torch.arange(hidden_old) for g in range(4)])


def _input_cols(layer: int, width_old: int, hidden_old: int, hidden_new: int) -> torch.Tensor:
    """Indices of the trained inputs in the new layer's input: the embedding's first ``width_old``
    channels for layer 0, the trained units of both directions ([forward | backward]) above."""
    if layer == 0:
        return torch.arange(width_old)
    return torch.cat([torch.arange(hidden_old), hidden_new + torch.arange(hidden_old)])


@torch.no_grad()
def widen_speech_path(source: ScanTalk, target: ScanTalk, *, noise_std: float = 0.01,
                      generator: torch.Generator | None = None) -> ScanTalk:
    """Fill ``target`` (wider ``temporal_width``, otherwise the same architecture) from ``source``.

    Args:
        source: the trained model (BiLSTM, any temporal width not above the target's).
        target: the model to fill (modified in place and returned); its audio encoder is left as it is.
        noise_std: standard deviation of the new units' weights (0: exact copy of the function).
        generator: random source for those weights.

    Raises:
        ConfigError: not BiLSTMs, different layer counts or latents, or a target not wider.
    """
    sc, tc = source.config, target.config
    if sc.temporal != "lstm" or tc.temporal != "lstm":
        raise ConfigError("widen_speech_path needs BiLSTM temporal modules in both models")
    if sc.temporal_layers != tc.temporal_layers or sc.latent != tc.latent:
        raise ConfigError(f"widen_speech_path needs the same latent and layer count, got "
                          f"{sc.latent}/{sc.temporal_layers} and {tc.latent}/{tc.temporal_layers}")
    w_old, w_new = sc.speech_width, tc.speech_width
    if w_new < w_old:
        raise ConfigError(f"the target's temporal width {w_new} is below the source's {w_old}")
    h_old, h_new = w_old // 2, w_new // 2

    # Everything but the speech path: the same shapes.
    skip = ("audio_encoder.", "audio_embedding.", "lstm.", "temporal_projection.")
    state = {k: v for k, v in source.state_dict().items() if not k.startswith(skip)}
    missing = [k for k in state if k not in target.state_dict()]
    if missing:
        raise ConfigError(f"widen_speech_path: the target has no {missing[:3]}")
    target.load_state_dict(state, strict=False)

    def noise_like(t: torch.Tensor) -> torch.Tensor:
        return torch.randn(t.shape, generator=generator, dtype=t.dtype) * noise_std

    emb_s, emb_t = source.audio_embedding, target.audio_embedding
    emb_t.weight.copy_(noise_like(emb_t.weight))
    emb_t.bias.zero_()
    emb_t.weight[:w_old] = emb_s.weight
    emb_t.bias[:w_old] = emb_s.bias

    rows = _gate_rows(h_old, h_new)
    lstm_s, lstm_t = source.temporal_module, target.temporal_module
    for layer in range(tc.temporal_layers):
        cols = _input_cols(layer, w_old, h_old, h_new)
        for suffix in ("", "_reverse"):
            k = f"l{layer}{suffix}"
            for name, in_idx in ((f"weight_ih_{k}", cols), (f"weight_hh_{k}", torch.arange(h_old))):
                dst, src = getattr(lstm_t, name), getattr(lstm_s, name)
                dst.copy_(noise_like(dst))
                dst[rows[:, None], in_idx[None, :]] = src
            for name in (f"bias_ih_{k}", f"bias_hh_{k}"):
                dst = getattr(lstm_t, name)
                dst.zero_()
                dst[rows] = getattr(lstm_s, name)

    proj = target.temporal_projection
    if proj is not None:
        proj.weight.copy_(noise_like(proj.weight))
        proj.bias.zero_()
        out_cols = _input_cols(1, w_old, h_old, h_new)  # the trained units of both directions
        src_proj = source.temporal_projection
        if src_proj is None:  # the source's latent is its BiLSTM output itself
            proj.weight[torch.arange(2 * h_old)[:, None], out_cols[None, :]] = torch.eye(2 * h_old)
        else:
            proj.weight[:, out_cols] = src_proj.weight
            proj.bias.copy_(src_proj.bias)
    return target


def _differences(wanted: Mapping[str, Any], have: Mapping[str, Any], prefix: str = "") -> list[str]:
    """The keys of ``wanted`` whose value ``have`` does not share (nested dicts compared key by key)."""
    out = []
    for k, v in wanted.items():
        got = have.get(k)
        if isinstance(v, Mapping) and isinstance(got, Mapping):
            out += _differences(v, got, f"{prefix}{k}.")
        elif (list(v) if isinstance(v, (list, tuple)) else v) != (list(got) if isinstance(got, (list, tuple)) else got):
            out.append(f"{prefix}{k} = {v!r} (init_from has {got!r})")
    return out


def check_init_architecture(init_from: str, wanted: Mapping[str, Any], have: Mapping[str, Any]) -> None:
    """``init_from`` fixes the architecture: a [model] section that says otherwise would be ignored
    silently, so it is an error (run-time settings such as the decoder's frame chunk, and the rest
    latent, which the trainer drops, may differ)."""
    runtime = {"decoder_frame_chunk", "checkpoint_decoder", "rest_latent"}
    diff = _differences({k: v for k, v in wanted.items() if k not in runtime}, have)
    if diff:
        raise ConfigError(f"init_from {init_from} has another architecture than [model]: {'; '.join(diff)}. "
                          "Widen it first (scantalk.train.widen) or drop the differing [model] keys")
