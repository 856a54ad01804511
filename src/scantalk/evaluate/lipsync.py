"""Lip-sync scores on speech with phone alignments, that voice activity or a time shift cannot fake.

Input: the lip gap of a predicted sequence over time (the vertical distance between an upper-
and a lower-lip vertex set, metres in the model frame) and a phone alignment of its audio.
Scores of one clip (:func:`score_gap`):

- ``opening_mm``: the median gap above rest over the frames of the open vowels
  (AA AE AH AO AW AY), in millimetres; ``opening_rel``: the same over the mouth width
  (for meshes that are not in metres). Rest = the median gap over the silence frames.
- ``closure``: the fraction of p/b/m phones whose minimum gap inside the phone interval is
  below ``max(1 mm, 25 % of the opening)`` above rest.
- ``r_speech``: the Pearson correlation of the gap with the phone-class opening profile
  (:data:`PHONE_OPENING`, smoothed) over the SPEECH frames only: silence is excluded, so a
  signal that only says "someone is talking" (voice activity) scores about 0.
- ``closure_chance`` / ``r_speech_chance``: the same scores of the same gap circularly
  shifted in time by 0.5 s .. T - 0.5 s (averaged over the shifts): what an output that
  moves like this one, but out of sync with the phones, gets. The score only means
  something beside its chance.

:func:`pool_scores` pools clips: closure over all p/b/m phones, r_speech weighted by speech
frames, the opening as the median over all open-vowel frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from scantalk.data.alignments import PhoneInterval
from scantalk.data.synthetic.rig import locate_mouth
from scantalk.errors import MeshError
from scantalk.geometry.mesh import Mesh

#: Opening implied by each ARPAbet phone, 0 (closed) .. 1 (wide open).
PHONE_OPENING: dict[str, float] = {
    **dict.fromkeys(["AA", "AE", "AH", "AO", "AW", "AY"], 1.0),
    **dict.fromkeys(["EH", "ER", "EY", "OW", "OY", "UH", "HH"], 0.7),
    **dict.fromkeys(["IH", "IY", "UW", "W", "Y", "R", "L"], 0.45),
    **dict.fromkeys(["T", "D", "N", "S", "Z", "K", "G", "NG", "TH", "DH", "CH", "JH", "SH", "ZH"], 0.3),
    **dict.fromkeys(["F", "V"], 0.12),
    **dict.fromkeys(["P", "B", "M"], 0.0),
}
SILENCES = frozenset({"SIL", "SP", "SPN", "<SIL>", "NSN", "_", ""})
BILABIALS = frozenset({"P", "B", "M"})
OPEN_VOWELS = frozenset({"AA", "AE", "AH", "AO", "AW", "AY"})
#: closure threshold: max(CLOSURE_MIN_M, CLOSURE_FRACTION * opening) above rest
CLOSURE_MIN_M = 0.001
CLOSURE_FRACTION = 0.25
#: circular shifts for the chance level start / stop this far from 0 and T (seconds)
SHIFT_MARGIN_S = 0.5


def _is_silence(phone: str) -> bool:
    return phone.upper() in SILENCES


def phone_frames(phone: PhoneInterval, fps: float, num_frames: int) -> np.ndarray:
    """Frame ids whose centre ``(t + 0.5) / fps`` lies in the phone's interval; the nearest frame
    when the phone is shorter than a frame (empty only when it lies outside the sequence)."""
    a = int(np.ceil(phone.start * fps - 0.5))
    b = int(np.ceil(phone.end * fps - 0.5))
    if b <= a:
        b = a + 1 if phone.start * fps < num_frames else a
    return np.arange(max(a, 0), min(b, num_frames))


def speech_mask(phones: Sequence[PhoneInterval], fps: float, num_frames: int) -> np.ndarray:
    """(T,) bool: the frame lies inside a phone that is not silence."""
    mask = np.zeros(num_frames, dtype=bool)
    for p in phones:
        if not _is_silence(p.phone):
            mask[phone_frames(p, fps, num_frames)] = True
    return mask


def voice_activity(phones: Sequence[PhoneInterval], fps: float, num_frames: int) -> np.ndarray:
    """(T,) 1.0 while any phone is spoken, 0.0 in silence: the voice-activity baseline's shape."""
    return speech_mask(phones, fps, num_frames).astype(np.float64)


def expected_opening(phones: Sequence[PhoneInterval], fps: float, num_frames: int, smooth_s: float = 0.04) -> np.ndarray:
    """(T,) opening implied by the phones at each frame, 0..1, Gaussian-smoothed over ``smooth_s`` seconds.

    The smoothing is normalised over the speech frames only (silence frames are 0 and do not pull
    the profile down at the start and end of a phrase), so that the profile carries no voice
    activity: an output that only opens while someone speaks does not correlate with it.
    """
    signal = np.zeros(num_frames)
    speech = np.zeros(num_frames)
    for p in phones:
        if not _is_silence(p.phone):
            f = phone_frames(p, fps, num_frames)
            signal[f] = PHONE_OPENING.get(p.phone.upper(), 0.3)
            speech[f] = 1.0
    sigma = smooth_s * fps
    if sigma > 0.3:
        r = int(np.ceil(3 * sigma))
        k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
        num = np.convolve(signal, k, mode="same")
        den = np.convolve(speech, k, mode="same")
        signal = np.where(speech > 0, num / np.maximum(den, 1e-12), 0.0)
    return signal


def lip_gap(vertices: np.ndarray, upper_idx: np.ndarray, lower_idx: np.ndarray, up: int = 1) -> np.ndarray:
    """(T,) vertical gap between the upper- and lower-lip centroids per frame (data units, metres)."""
    v = np.asarray(vertices, dtype=np.float64)
    return v[:, upper_idx, up].mean(axis=1) - v[:, lower_idx, up].mean(axis=1)


@dataclass(frozen=True)
class LipVertices:
    """Where a mesh's lip gap is measured.

    ``upper`` / ``lower``: vertex ids; ``width``: the mouth width (corner to corner, mesh units);
    ``kind``: ``inner`` (the central half of the mouth-opening loop's two arcs) or ``outer``
    (no opening: the lip bulges 2-12 mm above and below the lip line, central half, front).
    """

    upper: np.ndarray
    lower: np.ndarray
    width: float
    kind: str


def lip_vertices(vertices: np.ndarray, faces: np.ndarray, kind: str = "auto") -> LipVertices:
    """The lip vertex sets of a neutral face in the model frame (metres, y up, +z front).

    ``kind``: ``inner``/``outer`` as in :class:`LipVertices`, or ``auto`` (inner when the mesh has a
    mouth opening, else outer).

    Raises:
        MeshError: no mouth can be located.
    """
    v = np.asarray(vertices, dtype=np.float64)
    mouth = locate_mouth(Mesh(v, np.asarray(faces)))
    c, hw = mouth.centre, mouth.half_width

    def central(ids: np.ndarray) -> np.ndarray:
        keep = np.abs(v[ids, 0] - c[0]) <= 0.5 * hw
        return ids[keep] if keep.any() else ids

    upper, lower = central(np.asarray(mouth.upper)), central(np.asarray(mouth.lower))
    inner_ok = mouth.has_opening and upper.size and lower.size and not np.intersect1d(upper, lower).size
    if kind == "inner" and not inner_ok:
        raise MeshError("lip_vertices: no mouth opening to measure the inner lips on")
    if kind != "outer" and inner_ok:
        return LipVertices(upper, lower, 2.0 * hw, "inner")
    near = (np.abs(v[:, 0] - c[0]) <= 0.5 * hw) & (v[:, 2] > c[2] - 0.01)
    dy = v[:, 1] - c[1]
    return LipVertices(np.flatnonzero(near & (dy > 0.002) & (dy < 0.012)),
                       np.flatnonzero(near & (dy < -0.002) & (dy > -0.012)), 2.0 * hw, "outer")


@dataclass(frozen=True)
class _Layout:
    """Frame sets of one alignment at one frame count (reused by every shift)."""

    silence: np.ndarray
    speech: np.ndarray
    open_vowels: np.ndarray
    bilabials: list[np.ndarray]
    profile: np.ndarray


def _layout(phones: Sequence[PhoneInterval], fps: float, num_frames: int) -> _Layout:
    sp = speech_mask(phones, fps, num_frames)
    vow = [phone_frames(p, fps, num_frames) for p in phones if p.phone.upper() in OPEN_VOWELS]
    bil = [f for f in (phone_frames(p, fps, num_frames) for p in phones if p.phone.upper() in BILABIALS) if f.size]
    vow_f = np.unique(np.concatenate(vow)) if vow else np.zeros(0, dtype=np.int64)
    return _Layout(np.flatnonzero(~sp), np.flatnonzero(sp), vow_f, bil, expected_opening(phones, fps, num_frames))


def _pearson(a: np.ndarray, b: np.ndarray) -> float:
    if a.size < 3 or np.std(a) < 1e-12 or np.std(b) < 1e-12:
        return 0.0
    return float(np.corrcoef(a, b)[0, 1])


def _scores(gap: np.ndarray, lay: _Layout) -> tuple[float, float, float, float]:
    """(rest, opening, closure, r_speech) of one gap signal (metres)."""
    rest = float(np.median(gap[lay.silence])) if lay.silence.size else float(np.min(gap))
    rel = gap - rest
    opening = float(np.median(rel[lay.open_vowels])) if lay.open_vowels.size else float("nan")
    thr = max(CLOSURE_MIN_M, CLOSURE_FRACTION * opening) if np.isfinite(opening) else CLOSURE_MIN_M
    closure = float(np.mean([rel[f].min() < thr for f in lay.bilabials])) if lay.bilabials else float("nan")
    r = _pearson(rel[lay.speech], lay.profile[lay.speech])
    return rest, opening, closure, r


def circular_shifts(num_frames: int, fps: float, max_shifts: int = 64) -> np.ndarray:
    """Frame shifts for the chance level: from 0.5 s to T - 0.5 s, at most ``max_shifts`` evenly spaced."""
    m = int(np.ceil(SHIFT_MARGIN_S * fps))
    if num_frames - m <= m:
        return np.zeros(0, dtype=np.int64)
    shifts = np.arange(m, num_frames - m + 1)
    if shifts.size > max_shifts:
        shifts = shifts[np.round(np.linspace(0, shifts.size - 1, max_shifts)).astype(int)]
    return shifts


def score_gap(
    gap: np.ndarray,
    phones: Sequence[PhoneInterval],
    fps: float,
    *,
    mouth_width: float | None = None,
    max_shifts: int = 64,
) -> dict[str, float]:
    """Scores of one clip (see the module docstring) from its (T,) lip gap in metres.

    Returns a JSON-ready dict: ``opening_mm``, ``opening_rel`` (NaN without ``mouth_width``),
    ``closure``, ``closure_chance``, ``r_speech``, ``r_speech_chance``, ``rest_mm``, and the counts
    ``bilabials``, ``open_vowel_frames``, ``speech_frames``, ``frames``.
    """
    g = np.asarray(gap, dtype=np.float64).reshape(-1)
    T = g.size
    lay = _layout(phones, fps, T)
    rest, opening, closure, r = _scores(g, lay)
    shifted = [_scores(np.roll(g, int(s)), lay) for s in circular_shifts(T, fps, max_shifts)]
    nan = float("nan")
    return {
        "opening_mm": opening * 1000.0,
        "opening_rel": opening / mouth_width if mouth_width else nan,
        "closure": closure,
        "closure_chance": float(np.nanmean([s[2] for s in shifted])) if shifted and lay.bilabials else nan,
        "r_speech": r,
        "r_speech_chance": float(np.mean([s[3] for s in shifted])) if shifted else nan,
        "rest_mm": rest * 1000.0,
        "bilabials": float(len(lay.bilabials)),
        "open_vowel_frames": float(lay.open_vowels.size),
        "speech_frames": float(lay.speech.size),
        "frames": float(T),
    }


def score_sequence(
    vertices: np.ndarray,
    upper_idx: np.ndarray,
    lower_idx: np.ndarray,
    phones: Sequence[PhoneInterval],
    fps: float,
    *,
    mouth_width: float | None = None,
) -> dict[str, float]:
    """:func:`score_gap` of a (T, V, 3) sequence's lip gap (metres, y up)."""
    return score_gap(lip_gap(vertices, upper_idx, lower_idx), phones, fps, mouth_width=mouth_width)


def pool_scores(clips: Sequence[dict[str, float]], open_vowel_gaps: Sequence[np.ndarray] | None = None) -> dict[str, float]:
    """Pool per-clip scores: closure (and chance) over all p/b/m phones, r_speech (and chance)
    weighted by speech frames, the opening as the frame-weighted mean of the clip medians
    (or the median over ``open_vowel_gaps``, metres above rest, when given)."""
    nan = float("nan")
    if not clips:
        return {**{k: nan for k in ("opening_mm", "opening_rel", "closure", "closure_chance", "r_speech", "r_speech_chance")},
                "bilabials": 0.0, "speech_frames": 0.0, "clips": 0.0}
    bil = np.array([c["bilabials"] for c in clips])
    sp = np.array([c["speech_frames"] for c in clips])
    ov = np.array([c["open_vowel_frames"] for c in clips])

    def wmean(key: str, w: np.ndarray) -> float:
        vals = np.array([c[key] for c in clips], dtype=np.float64)
        ok = np.isfinite(vals) & (w > 0)
        return float((vals[ok] * w[ok]).sum() / w[ok].sum()) if ok.any() else nan

    opening = (float(np.median(np.concatenate(open_vowel_gaps))) * 1000.0 if open_vowel_gaps
               else wmean("opening_mm", ov))
    return {
        "opening_mm": opening,
        "opening_rel": wmean("opening_rel", ov),
        "closure": wmean("closure", bil),
        "closure_chance": wmean("closure_chance", bil),
        "r_speech": wmean("r_speech", sp),
        "r_speech_chance": wmean("r_speech_chance", sp),
        "bilabials": float(bil.sum()),
        "speech_frames": float(sp.sum()),
        "clips": float(len(clips)),
    }
