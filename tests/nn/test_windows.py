"""scantalk.nn.windows.run_windows: both blends, past context, overlaps longer than the hop."""

from __future__ import annotations

import numpy as np
import pytest

from scantalk.errors import ConfigError
from scantalk.nn.windows import run_windows, window_frames, window_plan

FPS = 30.0
SPF = 16000 / FPS  # samples per frame


def _truth(frames: np.ndarray) -> np.ndarray:
    return np.stack([np.sin(0.3 * frames), np.cos(0.11 * frames)], 1).astype(np.float32)


def _encode(seen: list[tuple[int, int, int]]):
    def encode(s0: int, s1: int, n: int) -> np.ndarray:
        seen.append((s0, s1, n))
        return _truth(np.round(s0 / SPF) + np.arange(n))  # a latent that depends on the absolute frame only
    return encode


def _decode(calls: list[int]):
    def decode(latent: np.ndarray) -> np.ndarray:
        calls.append(latent.shape[0])
        return np.repeat(np.tanh(latent)[:, None, :1], 4, axis=1).repeat(3, axis=2)
    return decode


@pytest.mark.parametrize(("window_s", "overlap_s", "context_s"), [(1.0, 0.4, 0.0), (0.75, 0.5, 1.0), (0.5, 0.3, 0.2)])
def test_both_blends_reproduce_a_window_independent_latent(window_s, overlap_s, context_s):
    total = 97
    plan = window_plan(total, FPS, window_s, overlap_s, context_s)
    context = int(round(context_s * FPS))
    for blend in ("output", "latent"):
        seen: list[tuple[int, int, int]] = []
        calls: list[int] = []
        out, _, _ = run_windows(plan, FPS, int(total * SPF), _encode(seen), _decode(calls), context=context,
                                blend=blend)
        assert out.shape == (total, 4, 3)
        np.testing.assert_allclose(out[:, 0, 0], np.tanh(_truth(np.arange(total))[:, 0]), atol=1e-6)
        assert [n for _, _, n in seen] == [b - max(a - context, 0) for a, b in plan]  # context frames encoded
        assert sum(calls) == (total if blend == "latent" else sum(b - a for a, b in plan))
        if blend == "latent":  # decoded window by window, up to where the next window starts
            assert calls == [e - s for s, e in zip([0] + [p[0] for p in plan[1:]], [p[0] for p in plan[1:]] + [total])
                             if e > s]


def test_overlaps_longer_than_half_the_window_are_allowed_but_not_the_whole_window():
    assert window_frames(30.0, 0.75, 0.5) == (22, 15)
    assert window_frames(30.0, 1.0, 2.0) == (30, 29)
    with pytest.raises(ConfigError, match="blend"):
        run_windows([(0, 10)], FPS, 10_000, _encode([]), _decode([]), blend="both")
    with pytest.raises(ConfigError, match="context"):
        window_plan(100, FPS, 1.0, 0.5, context_s=-1.0)
