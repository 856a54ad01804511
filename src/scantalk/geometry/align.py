"""Similarity transforms between a user's mesh frame and the model frame (the VOCA frame).

The model frame is the one ScanTalk trains in: metres, y up, the face looking +z, the
head centred near the origin with the nose tip near ``(0, -0.005, 0.078)`` (measured on the
VOCAset, BIWI_6 and Multiface templates). Raw xyz feed the mesh encoder, so units, pose and
position all matter.

A transform maps user coordinates ``x`` to model coordinates ``y = scale * R @ x + t``.
Per-vertex displacements map back to the user's frame with ``R.T @ d / scale``.

:func:`estimate_alignment` decides the transform from explicit choices (``scale``,
``units``, ``up``, ``forward``, a 4x4 ``matrix``) and, where none is given, from
heuristics:

1. units from the largest extent (a head or face is 0.12-0.5 m: an extent of 12-50 means
   centimetres, 120-500 millimetres); an extent that fits no unit is rescaled to a face
   width of 0.19 m and reported as unsure;
2. orientation: kept (y up, +z front is the convention of FLAME, BIWI, Multiface, ARKit,
   MediaPipe and most exporters) unless ``up``/``forward`` are given; for an open face
   mask whose area-weighted mean normal points far from +z the orientation is reported
   as suspicious (and corrected when ``auto_orient=True``);
3. position: a mesh already in the model frame (metres, x-centred, front-most point at
   z 0.05-0.11) is left where it is; otherwise it is centred in x, its front-most point
   put at z = 0.078 and the mean height of its frontal region at y = -0.01.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scantalk.errors import MeshError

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
_UNIT_SCALE = {"m": 1.0, "cm": 0.01, "mm": 0.001}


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
    def from_matrix(cls, matrix: np.ndarray) -> "Alignment":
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

    def to_dict(self) -> dict:
        return {
            "transform": self.alignment.to_dict(),
            "matrix": self.alignment.matrix().tolist(),
            "units": self.units,
            "confident": self.confident,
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


def guess_units(extent: float) -> tuple[str, float, bool]:
    """Largest bounding-box extent -> (units, scale to metres, confident)."""
    lo, hi = PLAUSIBLE_EXTENT_M
    for unit, factor in (("m", 1.0), ("cm", 0.01), ("mm", 0.001)):
        if lo <= extent * factor <= hi:
            return unit, factor, True
    return "unknown", FACE_WIDTH / max(extent, 1e-30), False


def _mean_normal(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    c = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return c.sum(axis=0) / max(np.linalg.norm(c, axis=1).sum(), 1e-30)


def estimate_alignment(
    vertices: np.ndarray,
    faces: np.ndarray | None = None,
    *,
    scale: float | None = None,
    units: str | None = None,
    up: str | None = None,
    forward: str | None = None,
    matrix: np.ndarray | None = None,
    auto_orient: bool = False,
    recentre: bool | None = None,
) -> AlignmentResult:
    """Decide the transform that puts a face mesh into the model frame.

    Args:
        vertices: (V, 3) user-frame positions, any units.
        faces: (F, 3) triangles (used for the orientation check), or None.
        scale: explicit factor from user units to metres (overrides ``units``).
        units: ``"m"``, ``"cm"`` or ``"mm"`` (overrides the guess).
        up, forward: the user's up and facing axes, e.g. ``"+z"`` and ``"-y"``.
        matrix: an explicit 4x4 user -> model similarity; overrides everything else.
        auto_orient: rotate an open face mask whose mean normal is far from +z.
        recentre: force (True) or forbid (False) moving the mesh; default: move it only
            when it does not already sit in the model frame.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3 or not np.isfinite(v).all():
        raise MeshError("alignment needs a finite (V, 3) vertex array with V >= 3")
    steps: list[str] = []
    warnings: list[str] = []
    if matrix is not None:
        al = Alignment.from_matrix(matrix)
        steps.append("used the explicit 4x4 transform")
        return AlignmentResult(al, "given", True, steps, warnings)

    confident = True
    extent = float((v.max(0) - v.min(0)).max())
    if scale is not None:
        if not np.isfinite(scale) or scale <= 0:
            raise MeshError(f"--scale must be a positive number, got {scale}")
        unit_name, s = "given", float(scale)
        steps.append(f"scaled by {s:g} (given)")
    elif units is not None:
        if units not in _UNIT_SCALE:
            raise MeshError(f"unknown units {units!r}: use one of {sorted(_UNIT_SCALE)}")
        unit_name, s = units, _UNIT_SCALE[units]
        steps.append(f"units {units} (given): scale {s:g}")
    else:
        unit_name, s, ok = guess_units(extent)
        if ok:
            steps.append(f"units guessed as {unit_name} from the extent {extent:.4g}: scale {s:g}")
        else:
            confident = False
            width = float(v[:, 0].max() - v[:, 0].min())
            s = FACE_WIDTH / max(width, 1e-30)
            warnings.append(
                f"the extent {extent:.4g} fits no unit (m, cm, mm) for a head: rescaled to a "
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
                if auto_orient:
                    # Rotate the mean normal onto +z, keeping the user's up as close to +y as possible.
                    up_guess = np.array([0.0, 1.0, 0.0])
                    if abs(direction @ up_guess) > 0.9:
                        up_guess = np.array([0.0, 0.0, 1.0])
                    r = rotation_from_up_forward(up_guess, direction)
                    steps.append("rotated the mean normal onto +z (auto orientation)")
                    warnings.append(msg + "; rotated automatically, pass --up/--forward to override")
                else:
                    warnings.append(msg + "; pass --up/--forward (or --auto-orient)")
                confident = False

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
    else:
        t = np.zeros(3)
        steps.append("position kept (already in the model frame)")
    return AlignmentResult(Alignment(s, r, t), unit_name, confident, steps, warnings)


def face_likeness(model_vertices: np.ndarray) -> dict[str, float | bool]:
    """How much the front of a mesh in the model frame looks like a face.

    Measures the nose prominence: along the midline, in 1 cm height bins, how far the
    front-most midline point stands out of the front-most cheek points 3.5 cm to either
    side (bins whose cheeks lie more than 5 cm behind the front are ignored). Faces measured
    here: 2.4-3.5 cm (FLAME, BIWI, Multiface, ARKit, MediaPipe, SFM, scans, a stylised head);
    a head-sized sphere: under 1 cm; a plane: 0.
    """
    v = np.asarray(model_vertices, dtype=np.float64)
    front = float(v[:, 2].max())
    bins = np.floor(v[:, 1] / 0.01).astype(np.int64)
    best = 0.0
    mid = np.abs(v[:, 0]) < 0.01
    left = np.abs(v[:, 0] + 0.035) < 0.008
    right = np.abs(v[:, 0] - 0.035) < 0.008
    for b in np.unique(bins[mid]):
        inb = bins == b
        zs = [v[inb & m, 2] for m in (mid, left, right)]
        if any(z.size == 0 for z in zs):
            continue
        cheek = 0.5 * (zs[1].max() + zs[2].max())
        if cheek < front - 0.05:
            continue
        best = max(best, float(zs[0].max() - cheek))
    return {"nose_prominence_m": best, "looks_like_face": bool(best > 0.015)}
