"""The audio side of the numpy engine: Whisper's log-mel and encoder, frame resampling, the BiLSTM.

Each function computes what its torch counterpart computes (same float32 weights, same formulas):

* :func:`log_mel` = :func:`scantalk.nn.audio.mel.log_mel_spectrogram` (Hann 400 periodic, hop 160,
  centred with reflection, last frame dropped, Slaney mel, log10, clamp to max - 8, (x + 4) / 4);
* :class:`LiteWhisperEncoder` = :class:`scantalk.nn.audio.whisper.WhisperScanTalkEncoder` in eval
  mode (conv-GELU-conv-GELU, positions, pre-norm layers, exact erf GELU, windows of 30 s or a
  shorter ``inference_positions`` window);
* :func:`interpolate_frames` = ``F.interpolate(mode="linear", align_corners=True)``;
* :class:`LiteBiLSTM` = ``torch.nn.LSTM(bidirectional=True, batch_first=True)`` with zero initial
  state (gates i, f, g, o). The recurrence is sequential by nature: the input projections of all
  frames are one GEMM per layer and direction, only the (1, H) x (H, 4H) step runs per frame.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.special import erf

from scantalk.constants import SAMPLE_RATE
from scantalk.errors import CheckpointError
from scantalk.nn.audio.mel_filters import mel_filter_bank
from scantalk.nn.windows import whisper_window_positions

__all__ = ["LiteBiLSTM", "LiteWhisperEncoder", "interpolate_frames", "log_mel"]

_N_FFT, _HOP = 400, 160
_MEL_PER_POSITION = 2
_WHISPER_HOP = 320


def _mel_filters(n_mels: int) -> np.ndarray:
    return mel_filter_bank(n_mels, _N_FFT, SAMPLE_RATE)


def log_mel(windows: np.ndarray, n_mels: int = 80) -> np.ndarray:
    """(B, N) float32 waveforms at 16 kHz -> (B, n_mels, N // 160) Whisper log-mel."""
    x = np.asarray(windows, dtype=np.float32)
    pad = _N_FFT // 2
    xp = np.pad(x, ((0, 0), (pad, pad)), mode="reflect")
    n_frames = 1 + (xp.shape[1] - _N_FFT) // _HOP
    idx = np.arange(_N_FFT)[None, :] + _HOP * np.arange(n_frames - 1)[:, None]  # the last frame is dropped
    window = (0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(_N_FFT) / _N_FFT)).astype(np.float32)  # periodic Hann
    spec = np.fft.rfft(xp[:, idx] * window, axis=-1)  # (B, frames, n_freq)
    power = (spec.real ** 2 + spec.imag ** 2).astype(np.float32)
    mel = np.einsum("mf,btf->bmt", _mel_filters(n_mels), power, optimize=True)
    logm = np.log10(np.maximum(mel, 1e-10))
    peak = logm.max(axis=(1, 2), keepdims=True)
    return ((np.maximum(logm, peak - 8.0) + 4.0) / 4.0).astype(np.float32)


def _gelu(x: np.ndarray) -> np.ndarray:
    """Exact GELU, x Phi(x), in place."""
    t = erf(x * np.float32(1.0 / np.sqrt(2.0)))
    t += 1.0
    t *= 0.5
    x *= t
    return x


def _layer_norm(x: np.ndarray, w: np.ndarray, b: np.ndarray, eps: float = 1e-5) -> np.ndarray:
    mean = x.mean(axis=-1, keepdims=True)
    var = np.square(x - mean).mean(axis=-1, keepdims=True)
    return (x - mean) / np.sqrt(var + eps) * w + b


def _conv1d(x: np.ndarray, w: np.ndarray, b: np.ndarray, stride: int, rows: slice | None = None) -> np.ndarray:
    """(C_in, L) -> (L_out, C_out) (or the output ``rows`` of it): kernel 3, padding 1, im2col + one GEMM."""
    c_in, length = x.shape
    l_out = (length + 2 - 3) // stride + 1
    r = rows if rows is not None else slice(0, l_out)
    xp = np.pad(x, ((0, 0), (1, 1)))
    t = np.arange(r.start, r.stop) * stride
    cols = np.stack([xp[:, t + j] for j in range(3)], axis=-1)  # (C_in, L_r, 3)
    cols = cols.transpose(1, 0, 2).reshape(len(t), c_in * 3)
    return cols @ w.reshape(w.shape[0], -1).T + b


class _Splitter:
    """Run independent pieces of work (row ranges, heads) on a few Python threads, BLAS at one thread."""

    def __init__(self, workers: int) -> None:
        self.workers = max(1, int(workers))

    def _ranges(self, n: int) -> list[slice]:
        k = min(self.workers, n)
        edges = np.linspace(0, n, k + 1).round().astype(int)
        return [slice(int(a), int(b)) for a, b in itertools.pairwise(edges)]

    def split(self, fn: Any, n: int) -> None:
        """``fn(slice)`` over ``workers`` contiguous ranges of range(n)."""
        parts = self._ranges(n)
        if len(parts) == 1:
            fn(parts[0])
            return
        list(_pool(self.workers).map(fn, parts))

    def rows(self, fn: Any, n: int) -> np.ndarray:
        """``fn(slice) -> (rows, ...)`` over ranges of range(n), stacked."""
        parts = self._ranges(n)
        if len(parts) == 1:
            return fn(parts[0])
        return np.concatenate(list(_pool(self.workers).map(fn, parts)), 0)


_POOLS: dict[int, Any] = {}


def _pool(workers: int) -> Any:
    """A process-wide thread pool of ``workers`` threads (created once)."""
    from concurrent.futures import ThreadPoolExecutor

    pool = _POOLS.get(workers)
    if pool is None:
        pool = _POOLS[workers] = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="scantalk-lite-audio")
    return pool


class LiteWhisperEncoder:
    """Whisper's encoder from its float32 state dict (keys of ``WhisperScanTalkEncoder``).

    Args:
        config: Whisper dims (``d_model``, ``encoder_layers``, ``encoder_attention_heads``,
            ``num_mel_bins``, ``max_source_positions``); weights: the state dict as numpy arrays.
    """

    def __init__(self, config: Mapping[str, Any], weights: Mapping[str, np.ndarray]) -> None:
        try:
            self.d_model = int(config["d_model"])
            self.heads = int(config["encoder_attention_heads"])
            self.n_mels = int(config.get("num_mel_bins", 80))
            self.max_positions = int(config.get("max_source_positions", 1500))
            n_layers = int(config["encoder_layers"])
            f32 = {k: np.asarray(v, dtype=np.float32) for k, v in weights.items()}
            self.conv = [(f32["conv1.weight"], f32["conv1.bias"]), (f32["conv2.weight"], f32["conv2.bias"])]
            self.positions = f32["embed_positions.weight"]
            self.final_ln = (f32["layer_norm.weight"], f32["layer_norm.bias"])
            self.layers = []
            for i in range(n_layers):
                p = f"layers.{i}."
                q, k, v = (f32[f"{p}self_attn.{n}_proj.weight"] for n in ("q", "k", "v"))
                self.layers.append({
                    "ln1": (f32[f"{p}self_attn_layer_norm.weight"], f32[f"{p}self_attn_layer_norm.bias"]),
                    # q, k, v in one GEMM; k has no bias (as Whisper)
                    "qkv_w": np.ascontiguousarray(np.concatenate([q, k, v], 0).T),
                    "qkv_b": np.concatenate([f32[f"{p}self_attn.q_proj.bias"], np.zeros(self.d_model, np.float32),
                                             f32[f"{p}self_attn.v_proj.bias"]]),
                    "out": (np.ascontiguousarray(f32[f"{p}self_attn.out_proj.weight"].T), f32[f"{p}self_attn.out_proj.bias"]),
                    "ln2": (f32[f"{p}final_layer_norm.weight"], f32[f"{p}final_layer_norm.bias"]),
                    "fc1": (np.ascontiguousarray(f32[f"{p}fc1.weight"].T), f32[f"{p}fc1.bias"]),
                    "fc2": (np.ascontiguousarray(f32[f"{p}fc2.weight"].T), f32[f"{p}fc2.bias"]),
                })
        except KeyError as exc:
            raise CheckpointError(f"Whisper weights: missing {exc.args[0]}") from None
        #: as WhisperScanTalkEncoder.inference_positions (see scantalk.nn.windows.encoder_window)
        self.inference_positions: int | None = None

    def window_positions(self, num_samples: int) -> int:
        """Encoder positions per window (the full window unless a shorter one is set and fits)."""
        return whisper_window_positions(num_samples, self.max_positions, self.inference_positions)

    def encode_mel(self, mel: np.ndarray, positions: int, workers: int = 1) -> np.ndarray:
        """(n_mels, 2 P) log-mel of one window -> (P, d_model) hidden states.

        ``workers`` Python threads split the rows (positions) of every per-position step and the heads
        of the attention; the result is the same (rows and heads are independent).
        """
        (w1, b1), (w2, b2) = self.conv
        run = _Splitter(workers)
        x = run.rows(lambda r: _gelu(_conv1d(mel, w1, b1, 1, r)), 2 * positions)  # (2P, D)
        xt = np.ascontiguousarray(x.T)
        x = run.rows(lambda r: _gelu(_conv1d(xt, w2, b2, 2, r)), positions)  # (P, D)
        x += self.positions[:positions]
        d, h = self.d_model, self.heads
        dh = d // h
        scale = np.float32(1.0 / np.sqrt(dh))
        for layer in self.layers:
            qkv = run.rows(lambda r, x=x, layer=layer: _layer_norm(x[r], *layer["ln1"]) @ layer["qkv_w"] + layer["qkv_b"],
                           positions)  # (P, 3D)
            att = np.empty((positions, d), dtype=np.float32)

            def heads(hs: slice, qkv: np.ndarray = qkv, att: np.ndarray = att) -> None:
                for j in range(hs.start, hs.stop):
                    q = qkv[:, j * dh:(j + 1) * dh] * scale
                    k = qkv[:, d + j * dh:d + (j + 1) * dh]
                    v = qkv[:, 2 * d + j * dh:2 * d + (j + 1) * dh]
                    sc = q @ k.T  # (P, P)
                    sc -= sc.max(axis=-1, keepdims=True)
                    np.exp(sc, out=sc)
                    sc /= sc.sum(axis=-1, keepdims=True)
                    att[:, j * dh:(j + 1) * dh] = sc @ v

            run.split(heads, h)

            def mlp(r: slice, x: np.ndarray = x, att: np.ndarray = att, layer: dict = layer) -> None:
                xr = x[r]
                xr += att[r] @ layer["out"][0] + layer["out"][1]
                y = _gelu(_layer_norm(xr, *layer["ln2"]) @ layer["fc1"][0] + layer["fc1"][1])
                xr += y @ layer["fc2"][0] + layer["fc2"][1]

            run.split(mlp, positions)
        return _layer_norm(x, *self.final_ln)

    def frame_features(self, waveform: np.ndarray, workers: int = 1) -> np.ndarray:
        """(N,) float32 waveform -> (ceil(N / 320), d_model) encoder output at 50 Hz."""
        n = waveform.shape[0]
        positions = self.window_positions(n)
        win = _MEL_PER_POSITION * positions * _HOP
        n_win = -(-n // win)
        padded = np.zeros(n_win * win, dtype=np.float32)
        padded[:n] = waveform
        mels = log_mel(padded.reshape(n_win, win), self.n_mels)
        if workers > 1:
            from threadpoolctl import threadpool_limits

            with threadpool_limits(limits=1, user_api="blas"):
                hidden = np.concatenate([self.encode_mel(m, positions, workers) for m in mels], 0)
        else:
            hidden = np.concatenate([self.encode_mel(m, positions) for m in mels], 0)
        return hidden[: -(-n // _WHISPER_HOP)]


def interpolate_frames(frames: np.ndarray, num_frames: int) -> np.ndarray:
    """(L, C) -> (T, C) linear resampling with aligned corners (first and last frame kept exactly)."""
    length = frames.shape[0]
    if length == num_frames:
        return frames
    if length == 1:
        return np.repeat(frames, num_frames, axis=0)
    # align_corners=True: output t samples input position t * (L - 1) / (T - 1)
    pos = np.arange(num_frames, dtype=np.float64) * ((length - 1) / max(num_frames - 1, 1))
    if num_frames == 1:
        pos = np.zeros(1)
    i0 = np.minimum(np.floor(pos).astype(np.int64), length - 1)
    i1 = np.minimum(i0 + 1, length - 1)
    w = (pos - i0).astype(np.float32)[:, None]
    return frames[i0] * (1.0 - w) + frames[i1] * w


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (np.tanh(0.5 * x) + 1.0)


class LiteBiLSTM:
    """A bidirectional multi-layer LSTM from torch's state-dict keys (``weight_ih_l0``, ``..._reverse``)."""

    def __init__(self, weights: Mapping[str, np.ndarray], prefix: str, num_layers: int) -> None:
        self.layers = []
        try:
            for layer in range(num_layers):
                dirs = []
                for suffix in ("", "_reverse"):
                    k = f"l{layer}{suffix}"
                    dirs.append((np.ascontiguousarray(np.asarray(weights[f"{prefix}weight_ih_{k}"], np.float32).T),
                                 np.ascontiguousarray(np.asarray(weights[f"{prefix}weight_hh_{k}"], np.float32).T),
                                 np.asarray(weights[f"{prefix}bias_ih_{k}"], np.float32)
                                 + np.asarray(weights[f"{prefix}bias_hh_{k}"], np.float32)))
                self.layers.append(dirs)
        except KeyError as exc:
            raise CheckpointError(f"the checkpoint has no {exc.args[0]} (not a bidirectional LSTM)") from None

    @staticmethod
    def _run(x: np.ndarray, w_ih: np.ndarray, w_hh: np.ndarray, bias: np.ndarray, reverse: bool) -> np.ndarray:
        t_len = x.shape[0]
        hidden = w_hh.shape[0]
        gates_in = x @ w_ih + bias  # (T, 4H): every frame's input projection in one GEMM
        h = np.zeros(hidden, np.float32)
        c = np.zeros(hidden, np.float32)
        out = np.empty((t_len, hidden), np.float32)
        steps = range(t_len - 1, -1, -1) if reverse else range(t_len)
        for t in steps:
            g = gates_in[t] + h @ w_hh
            i, f = _sigmoid(g[:hidden]), _sigmoid(g[hidden:2 * hidden])
            cell, o = np.tanh(g[2 * hidden:3 * hidden]), _sigmoid(g[3 * hidden:])
            c = f * c + i * cell
            h = o * np.tanh(c)
            out[t] = h
        return out

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """(T, D) -> (T, D) = [forward | backward] of the last layer."""
        h = np.asarray(x, dtype=np.float32)
        for fwd, bwd in self.layers:
            h = np.concatenate([self._run(h, *fwd, reverse=False), self._run(h, *bwd, reverse=True)], 1)
        return h
