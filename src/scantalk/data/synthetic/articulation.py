"""Visemes -> articulation parameter tracks, with Cohen-Massaro coarticulation.

Parameters (all in [0, 1], 0 = the neutral mesh):

- ``jaw_open``: jaw rotation (1 = the widest opening of the rig);
- ``lip_close``: the lips pressed together (p, b, m), 1 = upper and lower lip meet;
- ``lip_round``: rounding and protrusion (uw, ow, w, sh);
- ``lip_spread``: corners pulled outward (iy, ih, s);
- ``lower_lip_tuck``: lower lip raised and drawn in toward the upper teeth (f, v).

Each phone segment s has a target T[s, p] and a dominance D[s, p](t) = a[s, p] * exp(-(d / tau)^c),
with d the distance of t from the segment's core, tau the anticipatory scale before the segment and
the carry-over scale after it (times a window that fades it out at min(4 tau, MAX_REACH) from the core, so long pauses rest). A track is the dominance-weighted mean of the targets:
x_p(t) = sum_s D[s,p](t) T[s,p] / sum_s D[s,p](t) (Cohen & Massaro 1993). Strong dominance on
bilabial closure and f/v tuck makes those gestures reach their targets whatever the context;
weak dominance on k/g/h lets them take the shape of their neighbours.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from scantalk.data.synthetic.phonemes import VISEMES, to_visemes
from scantalk.errors import ConfigError
from scantalk.frames import frames_for_duration

#: parameter names, in the column order of every track array
PARAMS: tuple[str, ...] = ("jaw_open", "lip_close", "lip_round", "lip_spread", "lower_lip_tuck")

# viseme -> (targets (jaw, close, round, spread, tuck), dominance (jaw, close, round, spread, tuck))
_TABLE: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "sil": ((0.00, 0.00, 0.00, 0.00, 0.00), (1.0, 0.6, 0.6, 0.6, 0.6)),
    "PP": ((0.04, 1.00, 0.05, 0.00, 0.00), (2.0, 12.0, 0.5, 1.0, 6.0)),
    "FF": ((0.10, 0.00, 0.00, 0.10, 1.00), (2.0, 6.0, 0.5, 1.0, 12.0)),
    "TH": ((0.22, 0.00, 0.00, 0.20, 0.00), (2.0, 3.0, 0.6, 0.8, 3.0)),
    "DD": ((0.22, 0.00, 0.00, 0.15, 0.00), (1.2, 2.0, 0.3, 0.5, 2.0)),
    "SS": ((0.08, 0.00, 0.00, 0.40, 0.00), (2.5, 2.0, 0.6, 1.5, 2.0)),
    "CH": ((0.14, 0.00, 0.65, 0.00, 0.00), (2.5, 2.0, 3.0, 2.0, 2.0)),
    "KK": ((0.30, 0.00, 0.00, 0.05, 0.00), (0.8, 1.5, 0.2, 0.3, 1.5)),
    "HH": ((0.40, 0.00, 0.00, 0.05, 0.00), (0.3, 1.0, 0.1, 0.1, 1.0)),
    "RR": ((0.20, 0.00, 0.45, 0.00, 0.00), (1.2, 2.0, 1.5, 1.0, 2.0)),
    "WW": ((0.12, 0.00, 0.95, 0.00, 0.00), (3.0, 2.0, 6.0, 3.0, 2.0)),
    "YY": ((0.15, 0.00, 0.00, 0.60, 0.00), (1.5, 2.0, 1.0, 2.0, 2.0)),
    "AA": ((1.00, 0.00, 0.05, 0.10, 0.00), (2.5, 3.0, 0.8, 0.8, 3.0)),
    "AE": ((0.75, 0.00, 0.00, 0.45, 0.00), (2.0, 3.0, 0.8, 1.0, 3.0)),
    "AH": ((0.60, 0.00, 0.05, 0.10, 0.00), (1.8, 3.0, 0.6, 0.6, 3.0)),
    "AX": ((0.35, 0.00, 0.00, 0.05, 0.00), (0.8, 1.5, 0.3, 0.3, 1.5)),
    "AO": ((0.80, 0.00, 0.55, 0.00, 0.00), (2.0, 3.0, 1.5, 1.0, 3.0)),
    "OW": ((0.55, 0.00, 0.75, 0.00, 0.00), (1.8, 3.0, 2.0, 1.5, 3.0)),
    "UW": ((0.20, 0.00, 1.00, 0.00, 0.00), (1.5, 3.0, 3.0, 2.0, 3.0)),
    "UH": ((0.30, 0.00, 0.60, 0.00, 0.00), (1.2, 3.0, 1.5, 1.0, 3.0)),
    "IY": ((0.20, 0.00, 0.00, 0.90, 0.00), (1.5, 3.0, 1.5, 2.5, 3.0)),
    "IH": ((0.32, 0.00, 0.00, 0.60, 0.00), (1.2, 3.0, 1.0, 1.5, 3.0)),
    "ER": ((0.35, 0.00, 0.35, 0.00, 0.00), (1.2, 3.0, 1.0, 1.0, 3.0)),
}
assert set(_TABLE) == set(VISEMES)
_TARGETS = np.array([_TABLE[v][0] for v in VISEMES], dtype=np.float64)
_DOMINANCE = np.array([_TABLE[v][1] for v in VISEMES], dtype=np.float64)
_VINDEX = {v: i for i, v in enumerate(VISEMES)}
#: no segment influences the face further than this from its core (s)
MAX_REACH = 0.25
# per-parameter time-scale multipliers: closure and tuck are quick, ballistic gestures; rounding
# is anticipated long in advance (e.g. "s" in "soon" is already rounded)
_TAU_SCALE = np.array([1.0, 0.45, 1.4, 1.0, 0.5])


@dataclass(frozen=True)
class Style:
    """A speaker's articulation style.

    Attributes:
        gains: per-parameter amplitude multipliers (jaw, close, round, spread, tuck); closure is
            always kept at full strength so that bilabials seal.
        lead: seconds by which the motion precedes the audio events (positive = earlier).
        jitter: standard deviation (s) of the per-phone timing jitter (clipped to +-2 sigma).
        anticipation: anticipatory dominance scale tau (s), before each segment.
        carryover: carry-over dominance scale tau (s), after each segment.
        shape: exponent c of the dominance function.
    """

    gains: tuple[float, float, float, float, float] = (1.0, 1.0, 1.0, 1.0, 1.0)
    lead: float = 0.0
    jitter: float = 0.0
    anticipation: float = 0.07
    carryover: float = 0.05
    shape: float = 1.3

    @staticmethod
    def random(rng: np.random.Generator) -> "Style":
        """A plausible speaker style drawn from ``rng``."""
        g = rng.uniform([0.75, 1.0, 0.7, 0.7, 0.85], [1.3, 1.0, 1.3, 1.3, 1.1])
        return Style(
            gains=tuple(float(x) for x in g),  # type: ignore[arg-type]
            lead=float(rng.uniform(0.0, 0.012)),
            jitter=float(rng.uniform(0.0, 0.006)),
            anticipation=float(rng.uniform(0.055, 0.09)),
            carryover=float(rng.uniform(0.04, 0.065)),
            shape=float(rng.uniform(1.1, 1.6)),
        )

    def to_json(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Segment:
    """One viseme segment: ``viseme``, ``start``/``end`` in seconds."""

    viseme: str
    start: float
    end: float


def segments_from_phones(phones: list[tuple[str, float, float]], alphabet: str = "espeak") -> list[Segment]:
    """Phones [(symbol, start_s, end_s)] -> viseme segments (diphthongs split by their fractions)."""
    out: list[Segment] = []
    for sym, start, end in phones:
        if end < start:
            raise ConfigError(f"phone {sym!r} ends ({end}) before it starts ({start})")
        t = float(start)
        dur = float(end) - float(start)
        for vis, frac in to_visemes(sym, alphabet):
            out.append(Segment(vis, t, t + dur * frac))
            t += dur * frac
    return out


def articulation_tracks(segments: list[Segment], num_frames: int, fps: float, *,
                        style: Style | None = None, rng: np.random.Generator | None = None) -> np.ndarray:
    """Sample the coarticulated parameter tracks at ``fps``.

    Args:
        segments: viseme segments in time order (seconds).
        num_frames: T, the number of frames; frame k is at time k / fps.
        fps: frames per second.
        style: the speaker's style (default: neutral).
        rng: source of the timing jitter (needed only when ``style.jitter > 0``).

    Returns:
        (T, 5) float64 tracks in [0, 1], columns in :data:`PARAMS` order.
    """
    style = style or Style()
    if fps <= 0:
        raise ConfigError(f"fps must be positive, got {fps}")
    if num_frames <= 0:
        return np.zeros((0, len(PARAMS)))
    end_time = num_frames / fps
    segs = [Segment("sil", -0.5, 0.0)] + list(segments) + [
        Segment("sil", max(end_time, segments[-1].end if segments else 0.0), end_time + 0.5)]
    vidx = np.array([_VINDEX[s.viseme] for s in segs])
    start = np.array([s.start for s in segs])
    end = np.array([s.end for s in segs])
    shift = np.full(len(segs), -style.lead)
    if style.jitter > 0:
        if rng is None:
            raise ConfigError("articulation_tracks: style.jitter > 0 needs an rng")
        shift = shift + np.clip(rng.normal(0.0, style.jitter, len(segs)), -2 * style.jitter, 2 * style.jitter)
    start, end = start + shift, end + shift
    centre = 0.5 * (start + end)
    half = 0.5 * (end - start)
    core = 0.5 * half  # the middle half of each segment is at full dominance ...
    is_sil = vidx == _VINDEX["sil"]
    core = np.where(is_sil, np.maximum(half - 0.03, core), core)  # ... and pauses are at rest throughout
    t = np.arange(num_frames, dtype=np.float64) / fps  # (T,)
    dt = t[None, :] - centre[:, None]  # (S, T)
    d = np.maximum(np.abs(dt) - core[:, None], 0.0)
    tau = np.where(dt < 0, style.anticipation, style.carryover)[:, :, None] * _TAU_SCALE  # (S, T, P)
    x = d[:, :, None] / tau
    # exponential dominance with a finite support (it fades out 4 tau from the segment's core)
    reach = np.minimum(4.0 * tau, MAX_REACH)
    dom = (_DOMINANCE[vidx][:, None, :] * np.exp(-(x ** style.shape))
           * np.clip(1.0 - d[:, :, None] / reach, 0.0, 1.0) ** 2)
    dom = np.maximum(dom, 1e-12)
    tracks = np.einsum("stp,sp->tp", dom, _TARGETS[vidx]) / dom.sum(axis=0)
    # closure: sharpen so that a dominant bilabial seals fully, the others stay apart
    close = np.clip((tracks[:, 1] - 0.15) / 0.7, 0.0, 1.0)
    tracks[:, 1] = close * close * (3.0 - 2.0 * close)
    # f/v tuck: likewise, a dominant labiodental reaches the teeth
    tuck = np.clip((tracks[:, 4] - 0.1) / 0.6, 0.0, 1.0)
    tracks[:, 4] = tuck * tuck * (3.0 - 2.0 * tuck)
    gains = np.asarray(style.gains, dtype=np.float64)
    gains[1] = 1.0
    tracks = np.clip(tracks * gains[None, :], 0.0, 1.0)
    return tracks


def phones_to_tracks(phones: list[tuple[str, float, float]], num_frames: int, fps: float, *,
                     alphabet: str = "espeak", style: Style | None = None,
                     rng: np.random.Generator | None = None) -> np.ndarray:
    """Convenience: phones [(symbol, start_s, end_s)] -> (T, 5) tracks (see :func:`articulation_tracks`)."""
    return articulation_tracks(segments_from_phones(phones, alphabet), num_frames, fps, style=style, rng=rng)


def num_frames_for_duration(duration: float, fps: float) -> int:
    """T = round(duration * fps): the project's one frame-count rule (:mod:`scantalk.frames`)."""
    return frames_for_duration(duration, fps)
