"""Similarity transforms between a user's mesh frame and the model frame (the VOCA frame).

The model frame is the one ScanTalk trains in: metres, y up, the face looking +z, the
head centred near the origin with the nose tip near ``(0, -0.005, 0.078)`` (measured on the
VOCAset, BIWI_6 and Multiface templates). Raw xyz feed the mesh encoder, so units, pose and
position all matter.

A transform maps user coordinates ``x`` to model coordinates ``y = scale * R @ x + t``.
Per-vertex displacements map back to the user's frame with ``R.T @ d / scale``.

:func:`estimate_alignment` decides the transform, in this order of precedence:

1. an explicit 4x4 ``matrix`` (``--transform``);
2. user landmarks (``--landmarks``: iBUG-68 or FLAME-51 points or vertex ids), fitted by a
   similarity to the reference face's landmarks;
3. the **pose fit** from the geometry alone (:func:`scantalk.geometry.face.estimate_pose`: symmetry
   plane, profile search and ICP with scale against our procedural reference face), used when its
   confidence reaches :data:`~scantalk.geometry.face.CONFIDENCE_THRESHOLD` (or, reported as unsure,
   when it reaches :data:`UNSURE_FIT_MIN`, or is face-like at zero confidence, and the mesh's own axes fit
   clearly worse; or, trusted, when an
   unsure but face-like fit lands within 15 degrees of the file's own axes: the two cues agree). A fitted rotation within
   15 degrees of an axis-aligned one is snapped to it (files are usually axis-aligned, and captured faces
   differ from the one procedural reference face by up to ~12 degrees of pitch: registered Multiface
   templates, already in the model frame, fit 8.6-10.6 degrees off); the scale is
   snapped to m / cm / mm when the fit and the size agree within a factor 1.4 (or the fit alone within 8 %);
   otherwise the fitted scale is used as is (a face sized like the reference face). Unless the fit
   and the unit agree within a factor 1.12 the result is reported as unsure (``confident`` False:
   the pose is trusted, the size is a guess);
4. otherwise the axes as given (``up``/``forward``; default y up, +z front), the units from the size
   (:func:`scantalk.geometry.face.guess_units`: an extent of 0.1-1 means metres, 10-100 cm,
   100-1000 mm) and, for an open mask whose mean normal points away from +z, that normal turned
   onto +z; reported as unsure, with the flags that fix it.

``scale`` / ``units`` override the scale in every case but the matrix. Position: a mesh already in
the model frame (metres, x-centred, front-most point at z 0.05-0.11) is left where it is; a fitted
mesh has its nose tip put on the reference's; otherwise it is centred in x, its front-most point
put at z = 0.078 and the mean height of its frontal region at y = -0.01.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from scantalk.errors import MeshError
from scantalk.geometry.face.pose import (
    CONFIDENCE_THRESHOLD,
    PoseFit,
    estimate_pose,
    fit_landmarks,
    rotation_angle_deg,
)
from scantalk.geometry.face.pose_cache import cached_pose
from scantalk.geometry.face.reference import reference_face
from scantalk.geometry.face.units import UNIT_SCALE, UnitsGuess, guess_units, snap_scale

#: Model-frame anchors measured on the training templates (metres).
NOSE_TIP_Z = 0.078
FRONTAL_REGION_Y = -0.01
FACE_WIDTH = 0.19
PLAUSIBLE_EXTENT_M = (0.12, 0.5)

_AXES = {
    "+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0),
    "+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0),
    "+z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0),
}
#: see the module doc: larger than the fit's pitch bias on registered faces, small enough that a
#: uniformly random rotation is snapped in only ~2 % of cases
_SNAP_DEG = 15.0
#: the 24 axis-aligned rotations (the cube's rotation group)
_AXIS_ROTATIONS = list(np.rint(Rotation.create_group("O").as_matrix()))
#: an unsure fit is still used when its confidence reaches this and the mesh's own axes fit worse
#: by at least _UPRIGHT_GAP_MM (truncated cost): keeping the axes is then the worse bet
UNSURE_FIT_MIN = 0.01
_UPRIGHT_GAP_MM = 0.5
#: ... or, at zero confidence, when at least this share of the reference face lies within 6 mm and
#: the nose stands out (_CONFIRM_NOSE_MM): full Multiface heads fit right with 0.54 (under the
#: confidence ramp) and were left in the axes they arrived in
_USABLE_INLIERS = 0.5
#: an unsure fit near the file's own axes confirms them with at least this inlier share and nose (mm)
_CONFIRM_INLIERS = 0.6
_CONFIRM_NOSE_MM = 15.0


@dataclass(frozen=True)
class Alignment:
    """``model = scale * rotation @ user + translation`` (metres in the model frame)."""

    scale: float = 1.0
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        r = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)
        t = np.asarray(self.translation, dtype=np.float64).reshape(3)
        if not np.isfinite(self.scale) or self.scale <= 0:
            raise MeshError(f"alignment scale must be a positive number, got {self.scale}")
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise MeshError("alignment rotation must be a proper rotation matrix (orthonormal, det +1)")
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)

    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> Alignment:
        """From a 4x4 similarity matrix (uniform scale, rotation, translation)."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise MeshError(f"a transform must be a finite 4x4 matrix, got shape {m.shape}")
        if not np.allclose(m[3], [0, 0, 0, 1]):
            raise MeshError("the last row of a 4x4 transform must be [0, 0, 0, 1]")
        a = m[:3, :3]
        s = float(np.cbrt(np.linalg.det(a)))
        if s <= 0:
            raise MeshError("the 4x4 transform mirrors or collapses the mesh (det <= 0)")
        r = a / s
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-4):
            raise MeshError("the 4x4 transform is not a similarity (non-uniform scale or shear)")
        u, _, vt = np.linalg.svd(r)
        return cls(s, u @ vt, m[:3, 3])

    def matrix(self) -> np.ndarray:
        """The 4x4 matrix of this transform."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def to_model(self, points: np.ndarray) -> np.ndarray:
        """User-frame points (..., 3) -> model-frame points (..., 3), float64."""
        p = np.asarray(points, dtype=np.float64)
        return self.scale * p @ self.rotation.T + self.translation

    def to_user(self, points: np.ndarray) -> np.ndarray:
        """Model-frame points (..., 3) -> user-frame points (..., 3), float64."""
        p = np.asarray(points, dtype=np.float64)
        return ((p - self.translation) @ self.rotation) / self.scale

    def displacement_to_user(self, displacement: np.ndarray) -> np.ndarray:
        """Model-frame displacements (..., 3) -> user-frame displacements (..., 3)."""
        d = np.asarray(displacement)
        return (d @ self.rotation.astype(d.dtype)) / d.dtype.type(self.scale)

    def is_identity(self) -> bool:
        return bool(
            np.isclose(self.scale, 1.0)
            and np.allclose(self.rotation, np.eye(3))
            and np.allclose(self.translation, 0.0)
        )

    def to_dict(self) -> dict:
        return {
            "scale": self.scale,
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
        }


@dataclass(frozen=True)
class AlignmentResult:
    """The chosen transform and what was decided, for the user's report."""

    alignment: Alignment
    units: str
    confident: bool
    steps: list[str]
    warnings: list[str]
    confidence: float = 1.0
    method: str = "axes"
    pose: dict | None = None

    def to_dict(self) -> dict:
        return {
            "transform": self.alignment.to_dict(),
            "matrix": self.alignment.matrix().tolist(),
            "units": self.units,
            "confident": self.confident,
            "confidence": round(float(self.confidence), 4),
            "method": self.method,
            "pose_fit": self.pose,
            "steps": list(self.steps),
            "warnings": list(self.warnings),
        }


def axis_vector(name: str) -> np.ndarray:
    """'+y', '-z', 'x' ... -> unit vector."""
    key = name.strip().lower()
    if key in ("x", "y", "z"):
        key = "+" + key
    if key not in _AXES:
        raise MeshError(f"unknown axis {name!r}: use one of {sorted(_AXES)}")
    return np.array(_AXES[key])


def rotation_from_up_forward(up: np.ndarray, forward: np.ndarray) -> np.ndarray:
    """The rotation that takes the user's ``up`` to +y and ``forward`` to +z."""
    u = np.asarray(up, dtype=np.float64)
    f = np.asarray(forward, dtype=np.float64)
    u = u / np.linalg.norm(u)
    f = f - (f @ u) * u
    if np.linalg.norm(f) < 1e-8:
        raise MeshError("the up and forward axes must not be parallel")
    f = f / np.linalg.norm(f)
    x = np.cross(u, f)
    # Rows are the user-frame directions that become the model x, y, z axes.
    return np.stack([x, u, f])


def _mean_normal(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    c = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return c.sum(axis=0) / max(np.linalg.norm(c, axis=1).sum(), 1e-30)


def _axis_snap(rotation: np.ndarray, tolerance_deg: float = _SNAP_DEG) -> np.ndarray | None:
    """The axis-aligned rotation (one of 24) within ``tolerance_deg`` of ``rotation``, or None."""
    best = min(_AXIS_ROTATIONS, key=lambda q: rotation_angle_deg(q, rotation))
    return best if rotation_angle_deg(best, rotation) <= tolerance_deg else None


def _explicit_scale(scale: float | None, units: str | None, steps: list[str]) -> tuple[str, float] | None:
    if scale is not None:
        if not np.isfinite(scale) or scale <= 0:
            raise MeshError(f"--scale must be a positive number, got {scale}")
        steps.append(f"scaled by {float(scale):g} (given)")
        return "given", float(scale)
    if units is not None:
        if units not in UNIT_SCALE:
            raise MeshError(f"unknown units {units!r}: use one of {sorted(UNIT_SCALE)}")
        steps.append(f"units {units} (given): scale {UNIT_SCALE[units]:g}")
        return units, UNIT_SCALE[units]
    return None


#: a fitted scale within this factor of the unit the size suggests is taken to be that unit (faces
#: differ from the reference face that much: BIWI's fit 26 % off); within :data:`_UNIT_SURE` of it,
#: the unit is sure. Between the two the unit is still used, but reported as a guess: a mesh scaled
#: by an arbitrary factor near a unit looks the same (pose benchmark)
_UNIT_AGREEMENT = 1.4
_UNIT_SURE = 1.12


def _fitted_units(fit_scale: float, extent_unit: UnitsGuess) -> tuple[str, float, bool]:
    """(unit, scale, sure): the unit the size suggests when the fit agrees within
    :data:`_UNIT_AGREEMENT` (sure within :data:`_UNIT_SURE`), or the unit the fit alone is within
    8 % of (sure); else ``("unknown", fitted scale, False)``."""
    if extent_unit.scale_to_metres is not None:
        off = abs(np.log(fit_scale / extent_unit.scale_to_metres))
        if off < np.log(_UNIT_AGREEMENT):
            return extent_unit.unit, extent_unit.scale_to_metres, bool(off < np.log(_UNIT_SURE))
    unit, scale = snap_scale(fit_scale)
    return unit, scale, unit != "unknown"


def estimate_alignment(
    vertices: np.ndarray,
    faces: np.ndarray | None = None,
    *,
    scale: float | None = None,
    units: str | None = None,
    up: str | None = None,
    forward: str | None = None,
    matrix: np.ndarray | None = None,
    landmarks: np.ndarray | None = None,
    landmark_ids: np.ndarray | None = None,
    auto_orient: bool = True,
    recentre: bool | None = None,
    pose_cache: bool = False,
) -> AlignmentResult:
    """Decide the transform that puts a face mesh into the model frame.

    Precedence: an explicit 4x4 ``matrix``; then user ``landmarks``; then the pose fit
    (:func:`scantalk.geometry.face.estimate_pose`, when ``auto_orient`` and no ``up``/``forward``
    are given) if it is confident; otherwise the axes as given (default y up, +z front), the
    units from ``scale``/``units`` or the size, and a recentring. ``scale``/``units`` override
    the fitted scale in every case.

    Args:
        vertices: (V, 3) user-frame positions, any units.
        faces: (F, 3) triangles, or None (a point cloud).
        scale: explicit factor from user units to metres (overrides ``units``).
        units: ``"m"``, ``"cm"`` or ``"mm"`` (overrides the guess).
        up, forward: the user's up and facing axes, e.g. ``"+z"`` and ``"-y"`` (no pose fit then).
        matrix: an explicit 4x4 user -> model similarity; overrides everything else.
        landmarks: (K, 3) user-frame landmark positions, or (K,) vertex ids, of the iBUG-68
            landmarks ``landmark_ids`` (default: 0..67 for K = 68, FLAME's 51 = 17..67 for K = 51).
        auto_orient: fit the pose from the geometry (default); False keeps the given axes.
        recentre: force (True) or forbid (False) moving the mesh; default: move it only when it
            does not already sit in the model frame.
        pose_cache: take the pose fit from (and store it in) the content-addressed cache of
            :mod:`scantalk.geometry.face.pose_cache` (the same mesh is fitted once).
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3 or not np.isfinite(v).all():
        raise MeshError("alignment needs a finite (V, 3) vertex array with V >= 3")
    steps: list[str] = []
    warnings: list[str] = []
    if matrix is not None:
        al = Alignment.from_matrix(matrix)
        steps.append("used the explicit 4x4 transform")
        return AlignmentResult(al, "given", True, steps, warnings, confidence=1.0, method="transform")
    given = _explicit_scale(scale, units, steps)
    extent_unit = guess_units(v)
    if landmarks is not None:
        return _from_landmarks(v, landmarks, landmark_ids, given, extent_unit, steps, warnings)
    fit: PoseFit | None = None
    if auto_orient and up is None and forward is None and len(v) >= 20:
        fit = cached_pose(v, faces) if pose_cache else estimate_pose(v, faces)
        took = "from the cache" if fit.details.get("cache") == "hit" else f"{fit.seconds:.2f} s"
        steps.append(f"pose fit ({fit.method}, {fit.candidates} hypotheses, {took}): confidence "
                     f"{fit.confidence:.2f}, {100 * fit.inliers:.0f} % of the reference face within 6 mm")
        if fit.confidence >= CONFIDENCE_THRESHOLD:
            return _from_fit(v, fit, given, extent_unit, recentre, steps, warnings)
        if _confirms_file_axes(fit, extent_unit):
            # two independent cues agree: the file's own axes (files are usually upright) and a fit
            # that is a face (inliers, nose) landing within the snap angle of them
            steps.append(f"the pose fit (confidence {fit.confidence:.2f}) agrees with the file's own axes within "
                         f"{_SNAP_DEG:g} degrees: the mesh is taken as upright")
            res = _from_fit(v, fit, given, extent_unit, recentre, steps, warnings)
            return replace(res, method=fit.method + " (agrees with the file's axes)")
        if _fit_beats_axes(fit):
            # unsure, but the mesh's own axes fit clearly worse than the best fit: the fit is the
            # better bet (still reported as unsure, with the flags that fix it)
            res = _from_fit(v, fit, given, extent_unit, recentre, steps, warnings)
            res.warnings.append(
                f"the pose fit is unsure (confidence {fit.confidence:.2f} < {CONFIDENCE_THRESHOLD}) but fits far "
                "better than the axes as they are, so it was used; if the face is not upright and looking +z "
                "after alignment, pass --up/--forward, --landmarks FILE or a 4x4 --transform")
            return AlignmentResult(res.alignment, res.units, False, res.steps, res.warnings,
                                   confidence=fit.confidence, method=fit.method + " (unsure)", pose=res.pose)
        warnings.append(
            f"the pose fit is unsure (confidence {fit.confidence:.2f} < {CONFIDENCE_THRESHOLD}): kept the "
            "axes as they are (y up, face looking +z); if the face is not upright and looking +z, pass "
            "--up/--forward (e.g. --up +z --forward -y), --landmarks FILE or a 4x4 --transform"
        )
    res = _from_axes(v, faces, given, extent_unit, up, forward, auto_orient, recentre, steps,
                     warnings)
    if fit is not None:
        return AlignmentResult(res.alignment, res.units, False, res.steps, res.warnings,
                               confidence=fit.confidence, method="axes (pose fit unsure)", pose=fit.to_dict())
    return res


def _fit_beats_axes(fit: PoseFit) -> bool:
    """True when an unsure fit is still the better bet than the file's own axes: those fit worse by
    :data:`_UPRIGHT_GAP_MM` (truncated cost), and the fit is a face: a confidence of at least
    :data:`UNSURE_FIT_MIN`, or :data:`_USABLE_INLIERS` of the reference face within 6 mm and a nose
    standing out by :data:`_CONFIRM_NOSE_MM`."""
    face_like = fit.confidence >= UNSURE_FIT_MIN or (
        fit.inliers >= _USABLE_INLIERS and float(fit.details.get("nose_prominence_mm", 0.0)) >= _CONFIRM_NOSE_MM)
    return face_like and float(fit.details.get("upright_gap_mm", 0.0)) >= _UPRIGHT_GAP_MM


def _confirms_file_axes(fit: PoseFit, extent_unit: UnitsGuess) -> bool:
    """True when an unsure fit still confirms the mesh's own pose: within :data:`_SNAP_DEG` of no
    rotation, a metric-sized file (m, cm or mm from the extent), at least :data:`_CONFIRM_INLIERS` of
    the reference face within 6 mm and a nose standing out by :data:`_CONFIRM_NOSE_MM`. A uniformly
    random rotation lies that close to the identity in about 0.2 % of cases, so a wrong fit rarely
    passes; an upright FLAME, VOCAset, BIWI or Multiface file (fitted 1-11 degrees off) does."""
    return (extent_unit.scale_to_metres is not None
            and rotation_angle_deg(fit.rotation, np.eye(3)) <= _SNAP_DEG
            and fit.inliers >= _CONFIRM_INLIERS
            and float(fit.details.get("nose_prominence_mm", 0.0)) >= _CONFIRM_NOSE_MM)


def _place(v: np.ndarray, s: float, r: np.ndarray, unit_name: str, recentre: bool | None,
           steps: list[str]) -> np.ndarray:
    """Translation for scale ``s`` and rotation ``r`` by the size heuristics (see the module docstring)."""
    p = s * v @ r.T
    front = float(p[:, 2].max())
    x_centre = 0.5 * float(p[:, 0].max() + p[:, 0].min())
    in_frame = (
        unit_name in ("m", "given")
        and np.allclose(r, np.eye(3))
        and abs(x_centre) < 0.02
        and 0.05 <= front <= 0.11
    )
    if recentre is None:
        recentre = not in_frame
    if recentre:
        frontal = p[p[:, 2] > front - 0.03]
        t = np.array([-x_centre, FRONTAL_REGION_Y - float(frontal[:, 1].mean()), NOSE_TIP_Z - front])
        steps.append(f"moved by {np.round(t, 4).tolist()} m (centred, front-most point at z={NOSE_TIP_Z})")
        return t
    steps.append("position kept (already in the model frame)")
    return np.zeros(3)


def _from_axes(v: np.ndarray, faces: np.ndarray | None, given: tuple[str, float] | None, extent_unit: UnitsGuess,
               up: str | None, forward: str | None, mean_normal_fix: bool, recentre: bool | None,
               steps: list[str], warnings: list[str]) -> AlignmentResult:
    confident = True
    if given is not None:
        unit_name, s = given
    elif extent_unit.scale_to_metres is not None:
        unit_name, s = extent_unit.unit, extent_unit.scale_to_metres
        steps.append(f"units guessed as {unit_name} from the extent {extent_unit.largest_extent:.4g}: scale {s:g}")
    else:
        confident = False
        unit_name = "unknown"
        width = float(v[:, 0].max() - v[:, 0].min())
        s = FACE_WIDTH / max(width, 1e-30)
        warnings.append(
            f"the extent {extent_unit.largest_extent:.4g} fits no unit (m, cm, mm) for a head: rescaled to a "
            f"face width of {FACE_WIDTH} m; pass --scale or --units if this is wrong"
        )
    if up is not None or forward is not None:
        r = rotation_from_up_forward(axis_vector(up or "+y"), axis_vector(forward or "+z"))
        steps.append(f"rotated: up {up or '+y'} -> +y, forward {forward or '+z'} -> +z")
    else:
        r = np.eye(3)
        if faces is not None and len(faces):
            n = _mean_normal(v, np.asarray(faces))
            strength = float(np.linalg.norm(n))
            if strength > 0.3 and n[2] / strength < np.cos(np.radians(45)):
                direction = n / strength
                msg = (
                    f"the mesh's mean normal points along {np.round(direction, 2).tolist()}, not +z: "
                    "the face may not look +z (y up, +z front expected)"
                )
                if mean_normal_fix:
                    up_guess = np.array([0.0, 1.0, 0.0])
                    if abs(direction @ up_guess) > 0.9:
                        up_guess = np.array([0.0, 0.0, 1.0])
                    r = rotation_from_up_forward(up_guess, direction)
                    steps.append("rotated the mean normal onto +z (open mask)")
                    warnings.append(msg + "; rotated automatically, pass --up/--forward to override")
                else:
                    warnings.append(msg + "; pass --up/--forward")
                confident = False
    t = _place(v, s, r, unit_name, recentre, steps)
    return AlignmentResult(Alignment(s, r, t), unit_name, confident, steps, warnings, confidence=float(confident),
                           method="axes")


def _from_fit(v: np.ndarray, fit: PoseFit, given: tuple[str, float] | None, extent_unit: UnitsGuess,
              recentre: bool | None, steps: list[str], warnings: list[str]) -> AlignmentResult:
    sure = True
    if given is not None:
        unit_name, s = given
    else:
        unit_name, s, sure = _fitted_units(fit.scale, extent_unit)
        steps.append(f"fitted scale {fit.scale:.4g}" + (f": units {unit_name}" if unit_name != "unknown" else
                                                        " (no unit: the face is sized like the reference face)"))
    r = fit.rotation
    snapped = _axis_snap(r)
    if snapped is not None:
        r = snapped
        steps.append("rotation snapped to the nearest axis-aligned one (within "
                     f"{_SNAP_DEG:g} degrees)" if not np.allclose(r, np.eye(3)) else "the mesh is upright (y up, +z front)")
    else:
        steps.append(f"rotated by {rotation_angle_deg(r, np.eye(3)):.1f} degrees (pose fit)")
    if np.allclose(r, np.eye(3)) and unit_name in ("m", "given") and recentre is None:
        t = _place(v, s, r, unit_name, None, steps)
    else:
        # keep the point the fit put on the reference's nose tip where the fit put it
        nose = reference_face().nose_tip
        anchor = ((nose - fit.translation) @ fit.rotation) / fit.scale
        t = nose - s * r @ anchor
        if recentre is False:
            t = np.zeros(3)
        steps.append(f"moved by {np.round(t, 4).tolist()} m (the fitted nose tip on the reference's)")
    confident = sure
    if unit_name == "unknown" and not confident:
        # the pose is trusted, the size is not: it is the reference face's, not a measured one
        warnings.append(f"the fitted scale {fit.scale:.4g} fits no unit (m, cm, mm): the face was sized like "
                        "the reference face; pass --units or --scale if you know them")
    elif not confident:
        warnings.append(f"units {unit_name} guessed from the size: the fitted face is "
                        f"{100 * abs(fit.scale / s - 1):.0f} % off that size; pass --units or --scale if wrong")
    return AlignmentResult(Alignment(s, r, t), unit_name, confident, steps, warnings, confidence=fit.confidence,
                           method=fit.method, pose=fit.to_dict())


def _from_landmarks(v: np.ndarray, landmarks: np.ndarray, landmark_ids: np.ndarray | None,
                    given: tuple[str, float] | None, extent_unit: UnitsGuess, steps: list[str],
                    warnings: list[str]) -> AlignmentResult:
    lm = np.asarray(landmarks)
    if lm.ndim == 1:
        if not np.issubdtype(lm.dtype, np.integer) and not np.all(np.mod(lm, 1) == 0):
            raise MeshError("landmarks: a 1-D list must hold vertex ids")
        ids_v = lm.astype(np.int64)
        if ids_v.min() < 0 or ids_v.max() >= len(v):
            raise MeshError(f"landmarks: vertex ids must lie in 0..{len(v) - 1}")
        points = v[ids_v]
    elif lm.ndim == 2 and lm.shape[1] == 3:
        points = lm.astype(np.float64)
    else:
        raise MeshError(f"landmarks must be (K,) vertex ids or (K, 3) points, got shape {lm.shape}")
    k = len(points)
    if landmark_ids is None:
        if k == 68:
            landmark_ids = np.arange(68)
        elif k == 51:
            landmark_ids = np.arange(17, 68)
        else:
            raise MeshError(f"landmarks: {k} given; pass 68 (iBUG) or 51 (FLAME, no jaw line) landmarks")
    s_fit, r, t, res = fit_landmarks(points, landmark_ids)
    if given is not None:
        unit_name, s = given
    else:
        unit_name, s, _ = _fitted_units(s_fit, extent_unit)
    anchor = ((reference_face().nose_tip - t) @ r) / s_fit
    t = reference_face().nose_tip - s * r @ anchor
    steps.append(f"fitted {int(np.isin(landmark_ids, reference_face().landmark_ids).sum())} landmarks "
                 f"(RMS {res * 1000:.1f} mm), units {unit_name}")
    confident = res < 0.012
    if not confident:
        warnings.append(f"the landmarks fit the reference face poorly (RMS {res * 1000:.1f} mm): check their order")
    return AlignmentResult(Alignment(s, r, t), unit_name, confident, steps, warnings,
                           confidence=1.0 if confident else 0.0, method="landmarks")
