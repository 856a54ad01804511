"""Frozen-encoder feature cache: computed once, keyed by audio + encoder, atomic, self-healing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from scantalk.train.features import FeatureCache, encoder_fingerprint, waveform_hash


class CountingEncoder(torch.nn.Module):
    """A stand-in audio encoder: (B, N) -> (B, T, 4), counting its calls."""

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.proj = torch.nn.Linear(8, 4)
        self.calls = 0
        self.output_dim = 4

    def forward(self, waveform: torch.Tensor, num_frames: int) -> torch.Tensor:
        self.calls += 1
        assert not torch.is_grad_enabled()
        chunks = torch.nn.functional.interpolate(waveform[:, None, :], size=num_frames * 8, mode="linear")
        return self.proj(chunks.view(waveform.shape[0], num_frames, 8))


def _wave(seed: int, n: int = 1600) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal(n).astype(np.float32) * 0.1


def _patch_extract(monkeypatch) -> None:
    import scantalk.nn.audio as audio_mod  # noqa: F401 - may not exist yet

    monkeypatch.setattr(audio_mod, "extract_features", lambda enc, wav, T: enc(wav, T), raising=False)


def test_features_are_computed_once_and_reloaded(tmp_path: Path, monkeypatch) -> None:
    try:
        _patch_extract(monkeypatch)
    except ImportError:
        pass
    enc = CountingEncoder()
    cache = FeatureCache(tmp_path, enc, {"kind": "stand-in"})
    w = _wave(0)
    a = cache.get(w, 10)
    assert a.shape == (10, 4) and a.dtype == torch.float32 and enc.calls == 1
    b = cache.get(w, 10)
    assert enc.calls == 1 and torch.equal(a, b) and cache.hits == 1
    # a second cache object (a new process) reads the file instead of running the encoder
    enc2 = CountingEncoder()
    b2 = FeatureCache(tmp_path, enc2, {"kind": "stand-in"}).get(w, 10)
    assert enc2.calls == 0 and torch.equal(a, b2)
    # another number of frames or another waveform is another entry
    cache.get(w, 12)
    cache.get(_wave(1), 10)
    assert enc.calls == 3
    assert not list(Path(cache.directory).glob(".tmp-*")), "no temporary file left behind"


def test_key_depends_on_encoder_weights_and_config(tmp_path: Path) -> None:
    e0, e1 = CountingEncoder(0), CountingEncoder(1)
    assert encoder_fingerprint(e0, {"k": 1}) != encoder_fingerprint(e1, {"k": 1})
    assert encoder_fingerprint(e0, {"k": 1}) != encoder_fingerprint(e0, {"k": 2})
    assert encoder_fingerprint(e0, {"k": 1}) == encoder_fingerprint(CountingEncoder(0), {"k": 1})
    assert waveform_hash(_wave(0)) == waveform_hash(torch.from_numpy(_wave(0)))
    assert waveform_hash(_wave(0)) != waveform_hash(_wave(1))


def test_corrupt_entry_is_recomputed(tmp_path: Path) -> None:
    enc = CountingEncoder()
    cache = FeatureCache(tmp_path, enc, None)
    w = _wave(3)
    first = cache.get(w, 6)
    path = cache.path_for(waveform_hash(w), 6)
    path.write_bytes(b"truncated")
    again = cache.get(w, 6)
    assert enc.calls == 2 and torch.allclose(first, again)
