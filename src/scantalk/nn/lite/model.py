"""The numpy engine's ScanTalk: a checkpoint directory run without importing torch.

:func:`load_lite_model` reads ``config.json`` and ``model.safetensors`` (safetensors' numpy loader)
and the Whisper tiny.en weights from the conversion cache (:func:`~scantalk.nn.audio.whisper_ct2.
cached_encoder_arrays`); it returns None for what this engine does not run (another audio encoder,
another temporal module, dropout, a Whisper conversion not cached yet): the caller then takes the
torch path, which converts the weights once and fills the cache.

:func:`predict_displacements` is :func:`scantalk.nn.inference.predict_displacements` (same windows,
cross-fades and frame count) on this engine.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scantalk.constants import MIN_SAMPLES
from scantalk.errors import AudioError, CheckpointError
from scantalk.frames import num_frames
from scantalk.nn.checkpoint_format import (
    AUDIO_PREFIX,
    CHECKPOINT_FORMAT,
    CONFIG_NAME,
    WEIGHTS_NAME,
)
from scantalk.nn.lite.audio import LiteBiLSTM, LiteWhisperEncoder, interpolate_frames
from scantalk.nn.lite.diffusion_net import LiteDiffusionNet, LiteOperators
from scantalk.nn.windows import (
    context_frames,
    encoder_window,
    minus_rest,
    run_windows,
    window_plan,
)

__all__ = ["LiteConfig", "LiteScanTalk", "load_lite_model", "predict_displacements"]



@dataclass(frozen=True)
class LiteConfig:
    """What the engine needs from a checkpoint's ``model`` config (names as :class:`ScanTalkConfig`)."""

    latent: int
    n_block: int
    k_eig: int
    operator_method: str
    eps_mode: str
    fps: float
    temporal_layers: int
    decoder_frame_chunk: int
    temporal_width: int = 0
    rest_latent: tuple[float, ...] = ()


class LiteScanTalk:
    """ScanTalk's four stages in numpy (mesh encoder, Whisper + embedding + BiLSTM, decoder).

    Build it with :func:`load_lite_model`; the methods mirror :class:`scantalk.nn.scantalk.ScanTalk`.
    """

    engine = "numpy"

    def __init__(self, config: LiteConfig, weights: dict[str, np.ndarray], whisper: LiteWhisperEncoder) -> None:
        self.config = config
        self.encoder = LiteDiffusionNet(weights, "encoder.", config.n_block)
        self.decoder = LiteDiffusionNet(weights, "decoder.", config.n_block)
        try:
            self.embed_w = np.ascontiguousarray(weights["audio_embedding.weight"].T, dtype=np.float32)
            self.embed_b = np.asarray(weights["audio_embedding.bias"], dtype=np.float32)
        except KeyError as exc:
            raise CheckpointError(f"the checkpoint has no {exc.args[0]}") from None
        self.lstm = LiteBiLSTM(weights, "lstm.", config.temporal_layers)
        self.projection: tuple[np.ndarray, np.ndarray] | None = None
        if config.temporal_width not in (0, config.latent):  # ScanTalkConfig.temporal_projection
            try:
                self.projection = (np.ascontiguousarray(weights["temporal_projection.weight"].T, dtype=np.float32),
                                   np.asarray(weights["temporal_projection.bias"], dtype=np.float32))
            except KeyError as exc:
                raise CheckpointError(f"the checkpoint has no {exc.args[0]}") from None
        self.audio_encoder = whisper

    def prepare_operators(self, ops: Any) -> LiteOperators:
        """:class:`LiteOperators` of a ``SurfaceOperators`` (the model's ``k_eig`` pairs)."""
        if isinstance(ops, LiteOperators):
            return ops
        return LiteOperators.from_surface(ops, self.config.k_eig)

    def encode_mesh(self, template: np.ndarray, ops: LiteOperators) -> np.ndarray:
        """(V, 3) neutral mesh in metres -> (V, latent) geometry descriptor."""
        return self.encoder.forward(np.asarray(template, dtype=np.float32), ops)

    def encode_audio(self, waveform: np.ndarray, frames: int, workers: int = 1) -> np.ndarray:
        """(N,) float32 speech at 16 kHz -> (T, latent) audio latent for T = ``frames``."""
        feats = interpolate_frames(self.audio_encoder.frame_features(waveform, workers), int(frames))
        latent = self.lstm(feats @ self.embed_w + self.embed_b)
        if self.projection is not None:
            latent = latent @ self.projection[0] + self.projection[1]
        return latent

    def decode(self, geometry: np.ndarray, latent: np.ndarray, ops: LiteOperators, workers: int = 1) -> np.ndarray:
        """geometry (V, h) and latent (T, h) -> (T, V, 3) displacements (metres)."""
        return self.decoder.forward_broadcast(geometry, latent, ops, frame_chunk=self.config.decoder_frame_chunk,
                                              workers=workers)

    def rest_displacement(self, geometry: np.ndarray, ops: LiteOperators) -> np.ndarray | None:
        """(V, 3) the decoding of the config's rest latent (metres), or None (as the torch model)."""
        if not self.config.rest_latent:
            return None
        return self.decode(geometry, np.asarray(self.config.rest_latent, dtype=np.float32)[None], ops)[0]


_WHISPER_DIMS = ("d_model", "encoder_layers", "encoder_attention_heads", "num_mel_bins", "max_source_positions")


def _whisper_source(doc: dict[str, Any]) -> str | None:
    """``"cache"`` (the pinned tiny.en, weights from the conversion cache), ``"included"`` (a Whisper
    encoder stored in the checkpoint with its full dims) or None (not a Whisper this engine runs)."""
    audio = doc.get("model", {}).get("audio", {})
    if audio.get("kind") != "whisper":
        return None
    mode = doc.get("audio_weights", "included")
    if mode == "pretrained":
        return "cache" if audio.get("pretrained") == "tiny.en" and not audio.get("hf_config") else None
    if mode == "included" and all(k in (audio.get("hf_config") or {}) for k in _WHISPER_DIMS):
        return "included"
    return None


def _supported(doc: dict[str, Any], directory: Path) -> LiteConfig | None:
    m = doc.get("model", {})
    if _whisper_source(doc) is None or m.get("temporal") != "lstm" or m.get("dropout"):
        return None
    if m.get("in_channels", 3) != 3 or m.get("out_channels", 3) != 3:
        return None
    rest = m.get("rest_latent") or ()
    if rest and (len(rest) != int(m.get("latent", 0)) or not np.isfinite(np.asarray(rest, dtype=np.float64)).all()):
        raise CheckpointError(f"{directory / CONFIG_NAME}: rest_latent must hold {m.get('latent')} finite numbers, "
                              f"got {len(rest)}")
    try:
        return LiteConfig(latent=int(m["latent"]), n_block=int(m["n_block"]), k_eig=int(m["k_eig"]),
                          operator_method=str(m.get("operator_method", "auto")), eps_mode=str(m.get("eps_mode", "reference")),
                          fps=float(m.get("fps", 30.0)), temporal_layers=int(m.get("temporal_layers", 3)),
                          decoder_frame_chunk=int(m.get("decoder_frame_chunk", 16)),
                          temporal_width=int(m.get("temporal_width", 0)),
                          rest_latent=tuple(float(x) for x in m.get("rest_latent") or ()))
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{directory / CONFIG_NAME}: invalid model config ({exc})") from None


def load_lite_model(directory: str | Path, *, cache_dir: str | Path | None = None) -> LiteScanTalk | None:
    """The numpy engine for a checkpoint directory, or None where it does not apply (see the module docstring).

    Raises:
        CheckpointError: the directory is a checkpoint this engine supports but its files are broken.
    """
    from scantalk.nn.audio.whisper_ct2 import cached_encoder_arrays

    d = Path(directory)
    try:
        doc = json.loads((d / CONFIG_NAME).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None  # the torch loader gives the precise error
    if not isinstance(doc, dict) or doc.get("format") != CHECKPOINT_FORMAT:
        return None
    config = _supported(doc, d)
    if config is None:
        return None
    source = _whisper_source(doc)
    if source == "cache":
        whisper = cached_encoder_arrays(cache_dir)
        if whisper is None:
            return None
    from safetensors.numpy import load_file

    try:
        weights = load_file(str(d / WEIGHTS_NAME))
    except Exception as exc:
        raise CheckpointError(f"{d / WEIGHTS_NAME}: cannot read the weights ({exc})") from exc
    if source == "included":
        n = len(AUDIO_PREFIX)
        whisper = (doc["model"]["audio"]["hf_config"], {k[n:]: v for k, v in weights.items() if k.startswith(AUDIO_PREFIX)})
    return LiteScanTalk(config, weights, LiteWhisperEncoder(*whisper))


def predict_displacements(
    model: LiteScanTalk,
    template: np.ndarray,
    operators: Any,
    waveform: np.ndarray,
    fps: float,
    *,
    window_s: float = 20.0,
    overlap_s: float = 1.0,
    encoder_window_s: float | None = None,
    context_s: float = 0.0,
    blend: str = "latent",
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[np.ndarray, dict[str, float]]:
    """Model-frame displacements (T, V, 3) float32 and timings, as the torch path computes them.

    Args:
        model: the engine; template: (V, 3) neutral mesh in the model frame (metres);
        operators: its ``SurfaceOperators`` (or :class:`LiteOperators`); waveform: (N,) float32 at 16 kHz;
        fps: frame rate; window_s, overlap_s, encoder_window_s, context_s, blend, progress: as the
        torch path; workers: frame workers of the decoder.
    """
    wave = np.asarray(waveform, dtype=np.float32)
    if wave.ndim != 1 or wave.shape[0] < MIN_SAMPLES:
        raise AudioError(f"the waveform must be (N,) with N >= {MIN_SAMPLES} samples at 16 kHz, got shape {wave.shape}")
    if not np.isfinite(wave).all():
        raise AudioError("the waveform contains NaN or infinite samples")
    timings: dict[str, float] = {}
    total = num_frames(wave.shape[0], fps)
    t0 = time.perf_counter()
    ops = model.prepare_operators(operators)
    timings["operators_s"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    geometry = model.encode_mesh(template, ops)
    rest = model.rest_displacement(geometry, ops)
    timings["mesh_encoder_s"] = time.perf_counter() - t1
    plan = window_plan(total, fps, window_s, overlap_s, context_s)
    with encoder_window(model, encoder_window_s):
        out, audio_s, decode_s = run_windows(
            plan, fps, wave.shape[0], lambda s0, s1, n: model.encode_audio(wave[s0:s1], n, workers=workers),
            minus_rest(lambda latent: model.decode(geometry, latent, ops, workers=workers), rest),
            context=context_frames(fps, context_s), blend=blend, progress=progress)
    timings.update(audio_encoder_s=audio_s, decoder_s=decode_s, windows=float(len(plan)))
    return out, timings
