"""Lip-sync quality on real speech without ground-truth motion.

Given a predicted sequence and a phone alignment of its audio, these scores check what
a viewer checks: the lips close on bilabials (p, b, m), the mouth opens on open vowels,
and the mouth opening over time follows the opening implied by the phones.

The mouth opening of a frame is the vertical gap between the mean position of the
upper-lip and lower-lip vertex sets (metres in the model frame).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from scantalk.data.alignments import PhoneInterval

#: Opening implied by each ARPAbet phone, 0 (closed) .. 1 (wide open).
PHONE_OPENING: dict[str, float] = {
    **dict.fromkeys(["AA", "AE", "AH", "AO", "AW", "AY"], 1.0),
    **dict.fromkeys(["EH", "ER", "EY", "OW", "OY", "UH", "HH"], 0.7),
    **dict.fromkeys(["IH", "IY", "UW", "W", "Y", "R", "L"], 0.45),
    **dict.fromkeys(["T", "D", "N", "S", "Z", "K", "G", "NG", "TH", "DH", "CH", "JH", "SH", "ZH"], 0.3),
    **dict.fromkeys(["F", "V"], 0.12),
    **dict.fromkeys(["P", "B", "M"], 0.0),
    **dict.fromkeys(["SIL", "SP", "SPN", "<SIL>", "NSN"], 0.0),
}
BILABIALS = frozenset({"P", "B", "M"})
OPEN_VOWELS = frozenset({"AA", "AE", "AH", "AO", "AW", "AY"})


def expected_opening(phones: Sequence[PhoneInterval], fps: float, num_frames: int, smooth_s: float = 0.04) -> np.ndarray:
    """(T,) opening implied by the phones at each frame centre, Gaussian-smoothed over ``smooth_s``."""
    t = (np.arange(num_frames) + 0.5) / fps
    starts = np.array([p.start for p in phones])
    ends = np.array([p.end for p in phones])
    values = np.array([PHONE_OPENING.get(p.phone, 0.3) for p in phones])
    idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(phones) - 1)
    inside = t < ends[idx]
    signal = np.where(inside, values[idx], 0.0)
    sigma = smooth_s * fps
    if sigma > 0.3:
        r = int(np.ceil(3 * sigma))
        k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
        signal = np.convolve(np.pad(signal, r, mode="edge"), k / k.sum(), mode="valid")
    return signal


def mouth_opening(vertices: np.ndarray, upper_idx: np.ndarray, lower_idx: np.ndarray, up: int = 1) -> np.ndarray:
    """(T,) vertical gap between the upper- and lower-lip centroids, per frame (data units)."""
    v = np.asarray(vertices, dtype=np.float64)
    return v[:, upper_idx, up].mean(axis=1) - v[:, lower_idx, up].mean(axis=1)


def lipsync_scores(
    vertices: np.ndarray,
    upper_idx: np.ndarray,
    lower_idx: np.ndarray,
    phones: Sequence[PhoneInterval],
    fps: float,
    tolerance_frames: int = 1,
) -> dict[str, float]:
    """Scores of one sequence (T, V, 3) against its phone alignment.

    Returns:
        ``opening_correlation``: Pearson r between the measured and the phone-implied opening;
        ``bilabial_closure_rate``: share of p/b/m phones during which (within
        ``tolerance_frames``) the gap drops below 30 % of the mean open-vowel opening;
        ``bilabial_opening_mm`` / ``open_vowel_opening_mm``: mean opening relative to the
        rest opening (the median over silences; millimetres for metre data) at bilabials
        (their minimum) and at open vowels (their mean);
        ``open_vowel_ratio``: open-vowel opening change over the mean absolute change.
    """
    opening = mouth_opening(vertices, upper_idx, lower_idx)
    T = len(opening)

    def frames_of(p: PhoneInterval, tol: int) -> np.ndarray:
        a = max(int(np.floor(p.start * fps)) - tol, 0)
        b = min(int(np.ceil(p.end * fps)) + tol, T)
        return np.arange(a, b)

    silence = [frames_of(p, 0) for p in phones if PHONE_OPENING.get(p.phone, 0.3) == 0.0 and p.phone not in BILABIALS]
    silence = [f for f in silence if f.size]
    rest = float(np.median(opening[np.concatenate(silence)])) if silence else float(opening.min())
    rel = opening - rest
    expect = expected_opening(phones, fps, T)
    if np.std(rel) < 1e-12 or np.std(expect) < 1e-12:
        corr = 0.0
    else:
        corr = float(np.corrcoef(rel, expect)[0, 1])
    bil = [f for f in (frames_of(p, tolerance_frames) for p in phones if p.phone in BILABIALS) if f.size]
    vow = [f for f in (frames_of(p, 0) for p in phones if p.phone in OPEN_VOWELS) if f.size]
    vowel_open = float(np.mean([rel[f].mean() for f in vow])) if vow else float("nan")
    # A bilabial counts as closed when the gap drops to under 30 % of the open-vowel opening.
    if vow and vowel_open > 0:
        closure = [float(rel[f].min() <= 0.3 * vowel_open) for f in bil]
    else:
        closure = [0.0 for _ in bil]
    return {
        "opening_correlation": corr,
        "bilabial_closure_rate": float(np.mean(closure)) if closure else float("nan"),
        "bilabial_opening_mm": float(np.mean([rel[f].min() for f in bil]) * 1000) if bil else float("nan"),
        "open_vowel_opening_mm": vowel_open * 1000,
        "open_vowel_ratio": float(vowel_open / max(np.mean(np.abs(rel)), 1e-12)) if vow else float("nan"),
        "bilabials": float(len(bil)),
        "open_vowels": float(len(vow)),
    }
