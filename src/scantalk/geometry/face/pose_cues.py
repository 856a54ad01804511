"""Which fitted pose looks like an upright face: the cues :func:`~scantalk.geometry.face.pose.estimate_pose`
ranks its refined fits by, beside their cost (all lengths in the reference face's metres).

* a mouth below the fitted nose: an opening loop there, or, on a closed mouth where fits tie, a lip
  contact line that :func:`~scantalk.geometry.face.cut.cut_mouth_open` can cut open there;
* a nose that stands out of the cheeks.

A fit is ``(cost, s, R, t, inliers, rms, method)`` mapping the normalised sample ``(p - c0) / r0``
to the reference frame: ``z = s R x + t``.
"""

from __future__ import annotations

import numpy as np

from scantalk.geometry.face.cut import cut_mouth_open
from scantalk.geometry.face.features import face_likeness, mouth_opening_loop
from scantalk.geometry.face.reference import reference_face

__all__ = ["best_by_cues", "cuts_below_nose", "has_mouth_below_nose", "rotation_angle_deg"]

_MOUTH_BONUS_M = 0.001  # a mouth opening below the fitted nose counts as this much less cost
_NOSE_PENALTY_M = 0.0015  # no nose standing out of the cheeks costs this much more
_NOSE_SEARCH_M = 0.07  # the mesh's nose is looked for this far above and below a mouth opening
_MIDLINE_M = 0.012  # ... within this distance of the opening's centre across the face


def rotation_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (degrees) of the rotation ``a @ b.T`` (0 when the two rotations agree)."""
    c = (np.trace(np.asarray(a) @ np.asarray(b).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _model_frame(v: np.ndarray, c0: np.ndarray, r0: float, fit: tuple) -> np.ndarray:
    """The mesh's vertices where ``fit`` puts them in the model frame."""
    _, s, r, t = fit[:4]
    return (s / r0) * (v - c0) @ r.T + t


def has_mouth_below_nose(v: np.ndarray, f: np.ndarray, loops: list[np.ndarray], c0: np.ndarray, r0: float,
                         fit: tuple) -> bool:
    """Whether a mouth-opening loop lies below the fitted nose, with the mesh's own nose above it.

    The loop is looked for below the reference face's nose; the mesh's front-most point on the midline
    within :data:`_NOSE_SEARCH_M` of the loop must then lie above the loop's centre: on a poor fit of a
    face turned upside down (an open smile), an eye or the mouth itself can land below the reference
    nose, but the mesh's own nose is then below the "mouth"."""
    mv = _model_frame(v, c0, r0, fit)
    loop = mouth_opening_loop(mv, f, reference_face().nose_tip, loops=loops)
    if loop is None:
        return False
    c = mv[loop].mean(axis=0)
    near = (np.abs(mv[:, 0] - c[0]) < _MIDLINE_M) & (np.abs(mv[:, 1] - c[1]) < _NOSE_SEARCH_M)
    return bool(near.any()) and bool(mv[near][np.argmax(mv[near, 2]), 1] > c[1])


def cuts_below_nose(v: np.ndarray, f: np.ndarray, c0: np.ndarray, r0: float, fit: tuple) -> bool:
    """Whether a closed mouth's lip contact line is found below the fitted nose (and cut open)."""
    return cut_mouth_open(_model_frame(v, c0, r0, fit), f) is not None


def best_by_cues(fits: list[tuple], x: np.ndarray, v: np.ndarray, f: np.ndarray | None,
                 loops: list[np.ndarray], c0: np.ndarray, r0: float, *, lips: bool = False,
                 no_rival_m: float) -> tuple[tuple, float, float, float]:
    """(best fit, margin m, its nose prominence m, upright gap m) by the truncated cost and two cues of an upright face:

    * a mouth opening below the fitted nose counts as :data:`_MOUTH_BONUS_M` less cost (upside
      down or turned round, none is there); with ``lips``, where no fit has one (a closed mouth),
      a lip contact line that :func:`~scantalk.geometry.face.cut.cut_mouth_open` can cut open
      counts the same, tried only on the best fit and the (at most two) fits more than 30 degrees
      from it that the bonus could put ahead (the cut costs about 0.3 s on a 50k-vertex scan);
    * a nose that stands out of the cheeks (:func:`~scantalk.geometry.face.features.face_likeness`
      on the fitted sample): without one (the reference face laid on the back of a head, a dome,
      an egg) the fit costs up to :data:`_NOSE_PENALTY_M` more.

    The margin is the gap to the best fit whose rotation is more than 30 degrees away; the upright
    gap the one to the best fit within 20 degrees of the mesh's own axes (0 when that is the best);
    either is ``no_rival_m`` (the fit's cost truncation) when there is no such fit."""
    mouth = [bool(loops) and has_mouth_below_nose(v, f, loops, c0, r0, q) for q in fits]
    prom = [float(face_likeness(q[1] * x @ q[2].T + q[3])["nose_prominence_m"]) for q in fits]
    eff = [q[0] - (_MOUTH_BONUS_M if m else 0.0) + _NOSE_PENALTY_M * float(np.clip((0.02 - p) / 0.01, 0.0, 1.0))
           for q, m, p in zip(fits, mouth, prom)]
    order = np.argsort(eff, kind="stable")
    lip_line = [False] * len(fits)
    if lips and f is not None and not any(mouth):
        top = int(order[0])
        rivals = [int(i) for i in order[1:] if eff[i] - eff[top] < _MOUTH_BONUS_M
                  and rotation_angle_deg(fits[i][2], fits[top][2]) > 30.0][:2]
        if rivals:
            for i in [top, *rivals]:
                if cuts_below_nose(v, f, c0, r0, fits[i]):
                    lip_line[i] = True
                    eff[i] -= _MOUTH_BONUS_M
            order = np.argsort(eff, kind="stable")
    bi = int(order[0])
    best = fits[bi]
    others = [eff[i] for i in order[1:] if rotation_angle_deg(fits[i][2], best[2]) > 30.0]
    margin = (min(others) - eff[bi]) if others else no_rival_m
    if mouth[bi] or lip_line[bi]:
        best = (*best[:6], best[6] + ("+mouth" if mouth[bi] else "+lip-line"))
    # how much worse the mesh's own axes fit (the best fit within 20 degrees of no rotation)
    upright = [eff[i] for i in range(len(fits)) if rotation_angle_deg(fits[i][2], np.eye(3)) < 20.0]
    gap = (min(upright) - eff[bi]) if upright else no_rival_m
    return best, float(margin), prom[bi], float(gap)
