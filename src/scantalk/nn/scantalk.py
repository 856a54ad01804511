"""The ScanTalk model: DiffusionNet mesh encoder + speech encoder + temporal module + DiffusionNet decoder.

Pipeline (paper, Sec. 3; what the authors' code computes):

* the neutral mesh's xyz go through the DiffusionNet **encoder** -> per-vertex descriptors (V, h);
* the waveform goes through the audio encoder at the mesh frame rate -> (T, D), a linear
  ``audio_embedding`` D -> h and the temporal module (BiLSTM) -> per-frame latents (T, h);
* per frame and vertex the decoder input is ``concat[geometry (h) | audio (h)]`` (geometry FIRST);
* the DiffusionNet **decoder** (2h -> 3) predicts displacements; the output is
  ``template + displacement`` (T, V, 3), on the template's topology.

Submodule names follow the reference (``audio_encoder``, ``encoder``, ``decoder``,
``audio_embedding``, ``lstm``), so the state dict of the default configuration matches the
published checkpoints after renaming HuBERT's old weight-norm keys (:mod:`scantalk.nn.reference_keys`).

Units: metres in the VOCA frame (centred, y up, face looking +z); audio 16 kHz mono float32.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import torch
from torch import nn

from scantalk.errors import AudioError, ConfigError, MeshError, OperatorError
from scantalk.nn.audio import AudioEncoderConfig, build_audio_encoder
from scantalk.frames import num_frames
from scantalk.nn.diffusion_net import DiffusionNet, TorchOperators
from scantalk.nn.temporal import TEMPORAL_KINDS, build_temporal

__all__ = ["MIN_VERTICES", "ScanTalk", "ScanTalkConfig"]

#: Fewest vertices a mesh may have (a tetrahedron).
MIN_VERTICES = 4
OPERATOR_METHODS = ("auto", "cotan", "robust")
EPS_MODES = ("reference", "relative")


@dataclass(frozen=True)
class ScanTalkConfig:
    """Everything that defines a ScanTalk network (frozen; JSON via :meth:`to_json` / :meth:`from_json`).

    Attributes:
        in_channels: encoder input channels (3: raw xyz in metres).
        out_channels: decoder output channels (3: displacement in metres).
        latent: h, the size of the geometry descriptor and of the audio latent (decoder input 2h).
        width: DiffusionNet block width; n_block: blocks per DiffusionNet; mlp_hidden: block MLP sizes.
        dropout: DiffusionNet MLP dropout (p = 0.5), as the reference's flag.
        k_eig: eigenpairs of the operators the model expects.
        operator_method: ``compute_operators`` method ("auto" | "cotan" | "robust").
        eps_mode: operator epsilons, "reference" (absolute, checkpoint-compatible) or "relative".
        audio: the speech encoder (:class:`AudioEncoderConfig`); default: HuBERT-base architecture,
            random weights (use ``AudioEncoderConfig.paper_default("hubert")`` to start from the hub
            weights, as the paper).
        temporal: "lstm" (BiLSTM, the paper) | "gru" | "transformer" | "none".
        temporal_layers: layers of the temporal module; temporal_dropout: its dropout.
        temporal_width: width of the audio embedding and the temporal module; 0 = ``latent`` (the
            paper and the reference: a BiLSTM with latent/2 units per direction). Any other width adds
            ``temporal_projection`` (Linear width -> latent) in front of the decoder, so the decoder and
            its cost are unchanged while the speech path gets more capacity.
        rest_latent: the audio latent of silence (``latent`` floats) or empty. When set, inference
            subtracts the decoding of this latent from every frame (:meth:`ScanTalk.rest_displacement`),
            so that silence leaves the face where the input put it: a trained decoder's output for
            silence is a small constant offset (a few tenths of a mm), not zero. Computed from the
            model itself by :func:`scantalk.nn.inference.silence_latent`; training never uses it.
        decoder_frame_chunk: frames folded into the channels per decoder pass (speed / memory).
        checkpoint_decoder: recompute decoder chunks in backward (bounds training memory to one chunk).
        fps: default frame rate of :meth:`ScanTalk.predict`.
    """

    in_channels: int = 3
    out_channels: int = 3
    latent: int = 32
    width: int = 32
    n_block: int = 4
    mlp_hidden: tuple[int, ...] = (32, 32)
    dropout: bool = False
    k_eig: int = 128
    operator_method: str = "auto"
    eps_mode: str = "reference"
    audio: AudioEncoderConfig = field(default_factory=AudioEncoderConfig)
    temporal: str = "lstm"
    temporal_layers: int = 3
    temporal_dropout: float = 0.0
    temporal_width: int = 0
    rest_latent: tuple[float, ...] = ()
    decoder_frame_chunk: int = 16
    checkpoint_decoder: bool = False
    fps: float = 30.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "mlp_hidden", tuple(int(h) for h in self.mlp_hidden))
        try:
            object.__setattr__(self, "rest_latent", tuple(float(x) for x in self.rest_latent))
        except (TypeError, ValueError):
            raise ConfigError(f"ScanTalkConfig.rest_latent must be a list of numbers, got {self.rest_latent!r}") from None
        for name in ("in_channels", "out_channels", "latent", "width", "n_block", "k_eig", "decoder_frame_chunk"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ConfigError(f"ScanTalkConfig.{name} must be a positive integer, got {v!r}")
        if any(h < 1 for h in self.mlp_hidden):
            raise ConfigError(f"ScanTalkConfig.mlp_hidden must hold positive sizes, got {self.mlp_hidden}")
        if self.temporal not in TEMPORAL_KINDS:
            raise ConfigError(f"ScanTalkConfig.temporal {self.temporal!r} is not one of {TEMPORAL_KINDS}")
        tw = self.temporal_width
        if isinstance(tw, bool) or not isinstance(tw, (int, np.integer)) or tw < 0:
            raise ConfigError(f"ScanTalkConfig.temporal_width must be 0 (= latent) or a positive integer, got {tw!r}")
        if self.temporal in ("lstm", "gru") and self.speech_width % 2:
            raise ConfigError(f"a bidirectional {self.temporal} needs an even width, got {self.speech_width}")
        if self.temporal != "none" and self.temporal_layers < 1:
            raise ConfigError(f"ScanTalkConfig.temporal_layers must be >= 1, got {self.temporal_layers}")
        if not 0.0 <= float(self.temporal_dropout) < 1.0:
            raise ConfigError(f"ScanTalkConfig.temporal_dropout must be in [0, 1), got {self.temporal_dropout}")
        if self.operator_method not in OPERATOR_METHODS:
            raise ConfigError(f"ScanTalkConfig.operator_method {self.operator_method!r} is not one of {OPERATOR_METHODS}")
        if self.eps_mode not in EPS_MODES:
            raise ConfigError(f"ScanTalkConfig.eps_mode {self.eps_mode!r} is not one of {EPS_MODES}")
        if not isinstance(self.audio, AudioEncoderConfig):
            raise ConfigError(f"ScanTalkConfig.audio must be an AudioEncoderConfig, got {type(self.audio).__name__}")
        if self.rest_latent and (len(self.rest_latent) != self.latent
                                 or not all(math.isfinite(x) for x in self.rest_latent)):
            raise ConfigError(f"ScanTalkConfig.rest_latent must be empty or {self.latent} finite numbers, "
                              f"got {len(self.rest_latent)} values")
        if not (isinstance(self.fps, (int, float)) and math.isfinite(self.fps) and self.fps > 0):
            raise ConfigError(f"ScanTalkConfig.fps must be a positive number, got {self.fps!r}")

    @property
    def speech_width(self) -> int:
        """The width of the audio embedding and the temporal module (``temporal_width`` or ``latent``)."""
        return int(self.temporal_width) or self.latent

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict (inverse: :meth:`from_dict`)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["mlp_hidden"] = list(self.mlp_hidden)
        d["rest_latent"] = list(self.rest_latent)
        d["audio"] = self.audio.to_dict()
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ScanTalkConfig:
        """Build from :meth:`to_dict` output. Unknown keys raise ConfigError; missing keys take defaults."""
        if not isinstance(data, Mapping):
            raise ConfigError(f"ScanTalk config must be a dict, got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown ScanTalk config keys {unknown} (known: {sorted(known)})")
        kw = {k: copy.deepcopy(v) for k, v in data.items()}
        if "audio" in kw and not isinstance(kw["audio"], AudioEncoderConfig):
            kw["audio"] = AudioEncoderConfig.from_dict(kw["audio"])
        try:
            return cls(**kw)
        except TypeError as exc:
            raise ConfigError(f"invalid ScanTalk config: {exc}") from exc

    def to_json(self) -> str:
        """Pretty JSON text."""
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> ScanTalkConfig:
        """Parse :meth:`to_json` output (ConfigError on malformed JSON)."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"ScanTalk config is not valid JSON: {exc}") from exc
        return cls.from_dict(data)

    def replace(self, **changes: Any) -> ScanTalkConfig:
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)


class ScanTalk(nn.Module):
    """Speech-driven 3D face animation on any mesh topology (ScanTalk, ECCV 2024).

    Args:
        config: the architecture (default: the paper's).
        audio_encoder: use this already-built encoder instead of ``build_audio_encoder(config.audio)``
            (e.g. one loaded from a local pretrained directory); it must have ``output_dim``.
    """

    def __init__(self, config: ScanTalkConfig | None = None, *, audio_encoder: nn.Module | None = None) -> None:
        super().__init__()
        cfg = config if config is not None else ScanTalkConfig()
        if not isinstance(cfg, ScanTalkConfig):
            raise ConfigError(f"ScanTalk needs a ScanTalkConfig, got {type(cfg).__name__}")
        self.config = cfg
        # Registration order = the reference's state-dict order.
        self.audio_encoder = audio_encoder if audio_encoder is not None else build_audio_encoder(cfg.audio)
        audio_dim = int(getattr(self.audio_encoder, "output_dim"))
        dn = dict(width=cfg.width, n_block=cfg.n_block, mlp_hidden=cfg.mlp_hidden, dropout=cfg.dropout)
        self.encoder = DiffusionNet(cfg.in_channels, cfg.latent, **dn)
        self.decoder = DiffusionNet(2 * cfg.latent, cfg.out_channels, **dn, frame_chunk=cfg.decoder_frame_chunk,
                                    checkpoint_chunks=cfg.checkpoint_decoder)
        self.audio_embedding = nn.Linear(audio_dim, cfg.speech_width)
        temporal = build_temporal(cfg.temporal, cfg.speech_width, cfg.temporal_layers, dropout=cfg.temporal_dropout)
        self._temporal_name = "lstm" if cfg.temporal == "lstm" else "temporal"
        self.add_module(self._temporal_name, temporal)
        # Only with a temporal width other than the latent (never in reference checkpoints).
        self.temporal_projection = (nn.Linear(cfg.speech_width, cfg.latent) if cfg.speech_width != cfg.latent
                                    else None)
        # An untrained ScanTalk returns the template exactly (reference: decoder.last_lin starts at zero).
        nn.init.zeros_(self.decoder.last_lin.weight)
        nn.init.zeros_(self.decoder.last_lin.bias)

    # -- helpers ---------------------------------------------------------------------------------

    @property
    def temporal_module(self) -> nn.Module:
        """The temporal module ((B, T, h) -> (B, T, h)); stored as ``lstm`` for the BiLSTM."""
        return getattr(self, self._temporal_name)

    def _param(self) -> torch.Tensor:
        return next(p for p in self.decoder.parameters())

    def prepare_operators(self, ops: Any) -> TorchOperators:
        """TorchOperators on the model's device/dtype from a TorchOperators or a ``SurfaceOperators``.

        Raises:
            OperatorError: not operators, or fewer eigenpairs than ``config.k_eig`` (unless clamped to V).
        """
        p = self._param()
        k = self.config.k_eig
        if isinstance(ops, TorchOperators):
            t = ops
        elif all(hasattr(ops, a) for a in ("mass", "evals", "evecs", "grad_x", "grad_y")):
            n_avail = int(np.asarray(ops.evals).shape[0])
            t = TorchOperators.from_surface(ops, device=p.device, dtype=p.dtype, k_eig=min(k, n_avail))
        else:
            raise OperatorError(f"expected TorchOperators or SurfaceOperators, got {type(ops).__name__}")
        if t.k_eig > k:
            raise OperatorError(
                f"the operators hold {t.k_eig} eigenpairs but the model was built for k_eig={k}: "
                f"compute them with k_eig={k} (or TorchOperators.from_surface(..., k_eig={k}))"
            )
        if t.k_eig < k and t.k_eig < t.num_vertices:
            raise OperatorError(
                f"the operators hold {t.k_eig} eigenpairs but the model expects k_eig={k}; recompute them with k_eig={k}"
            )
        return t.to(p.device, p.dtype)

    def _template(self, template: Any, ops: TorchOperators | None = None) -> torch.Tensor:
        p = self._param()
        if isinstance(template, np.ndarray):
            template = torch.from_numpy(np.ascontiguousarray(template))
        if not isinstance(template, torch.Tensor):
            raise MeshError(f"template must be a (V, 3) array or tensor, got {type(template).__name__}")
        if template.dim() != 2 or template.shape[1] != 3:
            raise MeshError(f"template must have shape (V, 3), got {tuple(template.shape)}")
        v = template.shape[0]
        if v < MIN_VERTICES:
            raise MeshError(f"a mesh needs at least {MIN_VERTICES} vertices, got {v}")
        if not bool(torch.isfinite(template).all()):
            raise MeshError("template vertices contain NaN or infinite values")
        if ops is not None and ops.num_vertices != v:
            raise MeshError(f"template has {v} vertices but the operators were computed for {ops.num_vertices}")
        return template.to(device=p.device, dtype=p.dtype)

    def _waveform(self, waveform: Any) -> torch.Tensor:
        if isinstance(waveform, np.ndarray):
            waveform = torch.from_numpy(np.ascontiguousarray(waveform))
        if not isinstance(waveform, torch.Tensor):
            raise AudioError(f"waveform must be a 1-D array or tensor of 16 kHz samples, got {type(waveform).__name__}")
        if waveform.dim() == 2 and waveform.shape[0] == 1:
            waveform = waveform[0]
        if waveform.dim() != 1:
            raise AudioError(f"waveform must have shape (N,) (mono, 16 kHz), got {tuple(waveform.shape)}")
        if not waveform.is_floating_point():
            raise AudioError(f"waveform must be floating point in [-1, 1], got {waveform.dtype}")
        if not bool(torch.isfinite(waveform).all()):
            bad = int((~torch.isfinite(waveform)).sum())
            raise AudioError(f"waveform contains {bad} NaN or infinite samples")
        return waveform.to(self._param().device, torch.float32)

    # -- the four stages -------------------------------------------------------------------------

    def encode_mesh(self, vertices: torch.Tensor, ops: Any) -> torch.Tensor:
        """Geometry descriptor: vertices (V, 3) -> (V, h)."""
        ops = self.prepare_operators(ops)
        v = self._template(vertices, ops)
        return self.encoder(v[None], ops)[0]

    def encode_audio(self, waveform: torch.Tensor, num_frames: int) -> torch.Tensor:
        """Audio latent: waveform (B, N) at 16 kHz -> (B, T, h) with T = ``num_frames``."""
        feats = self.audio_encoder(waveform, num_frames)
        return self.audio_latent_from_features(feats)

    def audio_latent_from_features(self, features: torch.Tensor) -> torch.Tensor:
        """(B, T, D) audio-encoder features -> (B, T, h) (embedding + temporal module)."""
        if features.dim() != 3 or features.shape[-1] != self.audio_embedding.in_features:
            raise ConfigError(
                f"audio features must be (B, T, {self.audio_embedding.in_features}), got {tuple(features.shape)}"
            )
        latent = self.temporal_module(self.audio_embedding(features))
        return latent if self.temporal_projection is None else self.temporal_projection(latent)

    def decode(self, geometry: torch.Tensor, latent: torch.Tensor, ops: Any) -> torch.Tensor:
        """Displacements: geometry (V, h) and latent (T, h) -> (T, V, out_channels).

        The decoder input of frame t and vertex v is ``concat[geometry[v], latent[t]]`` (geometry first),
        evaluated without materialising the (T, V, 2h) tensor.
        """
        ops = self.prepare_operators(ops)
        h = self.config.latent
        if geometry.dim() != 2 or geometry.shape[1] != h or latent.dim() != 2 or latent.shape[1] != h:
            raise ConfigError(f"decode expects geometry (V, {h}) and latent (T, {h}), got "
                              f"{tuple(geometry.shape)} and {tuple(latent.shape)}")
        return self.decoder.forward_broadcast(geometry, latent, ops, frame_chunk=self.config.decoder_frame_chunk)

    def rest_displacement(self, geometry: torch.Tensor, ops: Any) -> torch.Tensor | None:
        """(V, 3) the decoding of ``config.rest_latent`` (metres), which inference subtracts from every
        frame; None when the config has no rest latent."""
        if not self.config.rest_latent:
            return None
        rest = torch.tensor(self.config.rest_latent, dtype=geometry.dtype, device=geometry.device)[None]
        return self.decode(geometry, rest, ops)[0]

    # -- end to end ------------------------------------------------------------------------------

    def forward(self, template: torch.Tensor, waveform: torch.Tensor, ops: Any, num_frames: int) -> torch.Tensor:
        """Animated vertices (T, V, 3) = template + decoder displacement, T = ``num_frames``.

        Args:
            template: (V, 3) neutral mesh in metres (VOCA frame), V >= 4.
            waveform: (N,) raw 16 kHz mono audio (normalised by the audio encoder as configured).
            ops: TorchOperators (or SurfaceOperators) of the template.
            num_frames: T >= 1 (in training: the number of ground-truth frames).
        Raises:
            MeshError, AudioError, OperatorError, ConfigError on bad input.
        """
        if isinstance(num_frames, bool) or not isinstance(num_frames, (int, np.integer)) or num_frames < 1:
            raise AudioError(f"num_frames must be a positive integer, got {num_frames!r}")
        ops = self.prepare_operators(ops)
        tmpl = self._template(template, ops)
        wav = self._waveform(waveform)
        latent = self.encode_audio(wav[None], int(num_frames))[0]
        geometry = self.encoder(tmpl[None], ops)[0]
        displacement = self.decode(geometry, latent, ops)
        rest = self.rest_displacement(geometry, ops)
        return tmpl[None] + (displacement if rest is None else displacement - rest[None])

    def predict(self, template: torch.Tensor, waveform: torch.Tensor, ops: Any, fps: float | None = None) -> torch.Tensor:
        """Inference: (T, V, 3) with T = :func:`scantalk.frames.num_frames` (N, fps) = round(N / 16 kHz * fps).

        Runs in eval mode without autograd (the module's mode is restored afterwards).
        """
        fps = self.config.fps if fps is None else fps
        wav = self._waveform(waveform)
        frames = num_frames(int(wav.shape[0]), fps)
        was_training = self.training
        self.eval()
        try:
            with torch.no_grad():
                return self.forward(template, wav, ops, frames)
        finally:
            self.train(was_training)

    def extra_repr(self) -> str:
        c = self.config
        return f"latent={c.latent}, width={c.width}, n_block={c.n_block}, audio={c.audio.kind}, temporal={c.temporal}"
