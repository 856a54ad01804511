"""Pose, scale and position of a face mesh from its geometry alone (any units, any rotation).

:func:`estimate_pose` finds the similarity ``model = scale * R @ user + t`` that puts a face, a
full head, a bust with shoulders, a face mask with ragged borders or a closed statue into the
model frame (metres, y up, looking +z, FLAME-like placement). Steps, on an area-uniform sample
of the surface normalised to unit RMS radius (so nothing depends on the units):

1. **symmetry planes**: 300 plane normals over a hemisphere, each scored by how well the
   mirrored sample lands on the surface (truncated nearest-neighbour distance), the best few
   refined coarse to fine by a Nelder-Mead search over the plane (two tilts and the offset) on the
   truncated mirror distance (the grid's 10-degree spacing and mirror ICP left planes 10-20 degrees
   off on some meshes, and the profile then matched an oblique section);
2. **profile search**: the surface's section by each plane is matched in 2D against the
   reference face's mid-sagittal profile (nose, lips, chin, forehead) over 36 angles x 2
   mirrorings x 9 scales x every section point as the nose tip, scored on a distance image;
3. **turn sweep**: the plane fixes the face only up to a turn about its normal (and a half turn
   that puts it upside down); the best hypothesis on the best plane is also tried at every 30
   degrees of that turn, both ways up, so a wrong profile match cannot hide the right pose (full
   Multiface heads: the profile's best matches all lay on other planes or turns);
4. **registration**: the best distinct profile matches and swept turns (plus the pose the mesh already has, when
   it is head-sized in m, cm or mm; distinct: 30 degrees apart in rotation or 2 cm in position, so a
   match slid down the face with about the right rotation cannot hide the right one) are refined by
   trimmed point-to-plane ICP with scale of the reference face (:mod:`.reference`, our procedural
   head) onto the surface, residuals measured in the reference's metres;
5. **choice** by the fit's cost and the cues of an upright face (:mod:`.pose_cues`: a mouth below
   the fitted nose, an opening or, where fits tie on a closed mouth, a lip line that can be cut
   open; a nose standing out of the cheeks);
6. **confidence** from the fit: the share of reference points within 6 mm of the surface, the
   trimmed residual and the margin over the best fit with a rotation more than 30 degrees away.

Large meshes are sampled (4,000 points), so the cost does not grow with the vertex count
beyond one pass over the faces.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from scantalk.geometry.face.pose_cues import best_by_cues, rotation_angle_deg
from scantalk.geometry.face.reference import reference_face
from scantalk.geometry.face.surface import plane_section, sample_surface
from scantalk.geometry.face.units import guess_units
from scantalk.geometry.topology import boundary_loops

__all__ = ["CONFIDENCE_THRESHOLD", "PoseFit", "estimate_pose", "fit_landmarks", "rotation_angle_deg"]

#: below this the CLI says the pose is unsure and suggests --up/--forward, --landmarks, --transform
CONFIDENCE_THRESHOLD = 0.5
_SAMPLES = 4000
_BACK_SAMPLES = 800  # sample points (a uniform subset: the sample is in random order) for the backward pairs
_INLIER_M = 0.006      # a reference point within 6 mm of the surface is an inlier
_TRUNC_M = 0.015       # residuals are truncated here when scoring (m, reference frame)
_PROFILE_TRUNC_M = 0.006
#: confidence ramps, calibrated on the pose benchmark (seed 1, 10 rotations per mesh; the reported run
#: uses seed 0): the lowest confident-but-wrong rate (under 1 %) with the most right fits confident.
#: The inlier share ramps from 0 to 1 between these, the margin up to this
_CONF_INLIERS = (0.55, 0.85)
_CONF_MARGIN_M = 0.00125
_REFINED = 5  # distinct coarse hypotheses refined by the full ICP (besides the sweep's)
_REFINE_ITERS, _REFINE_POINTS = 10, 400  # ICP steps and reference points of that refinement
_DISTINCT_SHIFT_M = 0.02  # hypotheses this far apart in position are distinct whatever their rotations
_SWEEP_STEPS = 12  # turns about the mirror plane's normal tried on the best hypothesis (see _sweep)


def _turn(axis: str, deg: float) -> np.ndarray:
    return Rotation.from_euler(axis, deg, degrees=True).as_matrix()


#: model-frame turns about the reference nose tip tried on the best hypotheses (see estimate_pose)
_VARIANTS = [("upside-down", _turn("z", 180)), ("turned-round", _turn("y", 180)), ("head-over", _turn("x", 180)),
             ("pitch+30", _turn("x", 30)), ("pitch-30", _turn("x", -30))]


@dataclass(frozen=True)
class PoseFit:
    """``model = scale * rotation @ user + translation`` and how well it fits.

    Attributes:
        scale: user units -> metres. rotation: (3, 3) proper rotation. translation: (3,) m.
        confidence: 0-1 (see the module docstring); ``>= CONFIDENCE_THRESHOLD`` means "trust it".
        inliers: share of reference-face points within 4 mm of the surface after the fit.
        residual_mm: RMS distance of the inlier reference points (mm, model frame).
        margin: truncated-cost gap (m) to the best fit with a rotation > 30 degrees away.
        symmetry: the best mirror-symmetry cost of the normalised sample (lower = more symmetric).
        method: ``"symmetry+profile+icp"``, ``"kept+icp"`` (the mesh's own pose refined) or ``"landmarks"``.
    """

    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    confidence: float
    inliers: float
    residual_mm: float
    margin: float
    symmetry: float
    method: str
    candidates: int = 0
    seconds: float = 0.0
    details: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"scale": self.scale, "rotation": self.rotation.tolist(), "translation": self.translation.tolist(),
                "confidence": round(self.confidence, 4), "inliers": round(self.inliers, 4),
                "residual_mm": round(self.residual_mm, 3), "margin": round(self.margin, 5),
                "symmetry": round(self.symmetry, 5), "method": self.method, "candidates": self.candidates,
                "seconds": round(self.seconds, 3), **self.details}


# ------------------------------------------------------------------------------------------ sampling
def _pca_normals(points: np.ndarray, tree: cKDTree, k: int = 12) -> np.ndarray:
    _, idx = tree.query(points, k=min(k, len(points)))
    nb = points[idx] - points[idx].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    return np.linalg.eigh(cov)[1][:, :, 0]


def _fibonacci_hemisphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1.0 - i / n  # (0, 1]
    phi = np.pi * (1 + 5 ** 0.5) * i
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


# ------------------------------------------------------------------------------------------ symmetry
def _mirror_cost(sub: np.ndarray, tree: cKDTree, n: np.ndarray, d: float, cap: float) -> tuple[float, np.ndarray]:
    refl = sub - 2.0 * (sub @ n - d)[:, None] * n[None]
    dist, idx = tree.query(refl, distance_upper_bound=cap)
    return float(np.minimum(dist, cap).mean()), idx


def _refine_plane(x: np.ndarray, tree: cKDTree, n: np.ndarray, d: float, points: int = 700,
                  caps: tuple[float, ...] = (0.12, 0.04)) -> tuple[np.ndarray, float]:
    """Mirror plane (unit normal, offset) refined from a seed by minimising the mean squared truncated
    distance of the mirrored sample to the surface (Nelder-Mead over two tilts and the offset), coarse
    to fine: the wide first cap (in units of the sample's RMS radius) sees the optimum from a seed
    10-20 degrees off, the narrow second one settles it to about a degree."""
    from scipy.optimize import minimize  # here, not at import: a cached fit never needs it (start-up)

    sub = x[:points]  # the sample is in random order: its head is a uniform subset
    for cap in caps:
        a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = np.cross(n, a)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)

        def plane(p: np.ndarray, n0: np.ndarray = n, d0: float = d, e1: np.ndarray = e1, e2: np.ndarray = e2
                  ) -> tuple[np.ndarray, float]:
            m = n0 + p[0] * e1 + p[1] * e2
            return m / np.linalg.norm(m), d0 + p[2]

        def cost(p: np.ndarray, cap: float = cap, plane=plane) -> float:
            m, off = plane(p)
            dist, _ = tree.query(sub - 2.0 * (sub @ m - off)[:, None] * m[None], distance_upper_bound=cap)
            return float(np.mean(np.minimum(dist, cap) ** 2))

        simplex = np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0, 0.05, 0.0], [0.0, 0.0, 0.02]])
        res = minimize(cost, np.zeros(3), method="Nelder-Mead",
                       options={"xatol": 5e-4, "fatol": 1e-8, "initial_simplex": simplex})
        n, d = plane(res.x)
    return n, float(d)


def _symmetry_planes(x: np.ndarray, tree: cKDTree, rng: np.random.Generator, keep: int = 3
                     ) -> list[tuple[np.ndarray, float, float]]:
    """Up to ``keep`` distinct mirror planes (normal, offset, cost) of the normalised sample ``x``."""
    sub = x[rng.choice(len(x), size=min(300, len(x)), replace=False)]
    dirs = _fibonacci_hemisphere(200)
    proj = sub @ dirs.T  # (S, D)
    offsets = np.median(proj, axis=0)
    cap = 0.15
    refl = sub[None] - 2.0 * (proj.T - offsets[:, None])[..., None] * dirs[:, None, :]
    dist, _ = tree.query(refl.reshape(-1, 3), distance_upper_bound=cap)
    cost = np.minimum(dist, cap).reshape(len(dirs), -1).mean(axis=1)
    order = np.argsort(cost)
    seeds: list[int] = []
    for i in order:
        if all(abs(dirs[i] @ dirs[j]) < np.cos(np.radians(20)) for j in seeds):
            seeds.append(int(i))
        if len(seeds) == 5:
            break
    planes = []
    for i in seeds:
        n, d = _refine_plane(x, tree, dirs[i].copy(), float(offsets[i]))
        c, _ = _mirror_cost(sub, tree, n, d, cap)
        planes.append((n, d, c))
    planes.sort(key=lambda p: p[2])
    out: list[tuple[np.ndarray, float, float]] = []
    for p in planes:
        if all(abs(p[0] @ q[0]) < np.cos(np.radians(10)) for q in out):
            out.append(p)
        if len(out) == keep:
            break
    return out


# ------------------------------------------------------------------------------------------ profile
def _plane_basis(n: np.ndarray) -> np.ndarray:
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(n, e1)], 1)  # (3, 2)


def _profile_candidates(section2d: np.ndarray, rng: np.random.Generator, top: int = 6
                        ) -> list[tuple[float, float, np.ndarray, np.ndarray]]:
    """Best (cost, k, A (2x2), t2) similarity maps of the reference profile onto the section.

    ``u = A @ (z, y) + t2`` maps reference profile points (metres) to section coordinates;
    ``k`` is the scale (section units per metre).
    """
    from scipy.ndimage import distance_transform_edt  # here, not at import (start-up)

    ref = reference_face()
    prof = ref.profile[::3]
    prof = prof[prof[:, 1] < 0.05]  # chin to brow: the forehead varies too much between people
    nose = int(np.argmax(prof[:, 0]))
    lo, hi = section2d.min(0), section2d.max(0)
    extent = float(np.max(hi - lo))
    if not extent > 0:
        return []
    pad = 0.6 * extent
    h = extent / 160.0
    origin = lo - pad
    shape = np.ceil((hi - lo + 2 * pad) / h).astype(int) + 1
    occ = np.ones(shape, bool)
    ij = np.floor((section2d - origin) / h).astype(int)
    occ[ij[:, 0], ij[:, 1]] = False
    dimg = distance_transform_edt(occ) * h
    anchors = section2d[rng.choice(len(section2d), size=min(60, len(section2d)), replace=False)]
    face_h = float(np.ptp(prof[:, 1]))
    scales = np.geomspace(0.3, 1.15, 9) * extent / face_h
    angles = np.radians(np.arange(0, 360, 10))
    rots = np.stack([np.stack([np.cos(angles), -np.sin(angles)], -1),
                     np.stack([np.sin(angles), np.cos(angles)], -1)], 1)  # (R, 2, 2)
    rel = prof - prof[nose]
    flat = dimg.ravel()
    results = []
    for k in scales:
        cap = _PROFILE_TRUNC_M * k
        for mirror in (1.0, -1.0):
            base = k * rel * np.array([1.0, mirror])  # (M, 2)
            turned = np.einsum("rij,mj->rmi", rots, base)  # (R, M, 2)
            pts = anchors[None, :, None, :] + turned[:, None]  # (R, A, M, 2)
            g = np.floor((pts - origin) / h).astype(np.int64)
            gi = np.clip(g[..., 0], 0, shape[0] - 1)
            gj = np.clip(g[..., 1], 0, shape[1] - 1)
            d = np.minimum(flat[gi * shape[1] + gj], cap)
            cost = d.mean(axis=2) / k  # (R, A) metres
            best_a = np.argmin(cost, axis=1)
            for ri in range(len(angles)):
                a_mat = k * rots[ri] @ np.diag([1.0, mirror])
                t2 = anchors[best_a[ri]] - a_mat @ prof[nose]
                results.append((float(cost[ri, best_a[ri]]), float(k), a_mat, t2, angles[ri], mirror))
    results.sort(key=lambda r: r[0])
    kept: list[tuple] = []
    for r in results:
        if all(r[5] != q[5] or abs(np.angle(np.exp(1j * (r[4] - q[4])))) > np.radians(15)
               or np.linalg.norm(r[3] - q[3]) > 0.03 * r[1] or max(r[1] / q[1], q[1] / r[1]) > 1.25 for q in kept):
            kept.append(r)
        if len(kept) == 12:
            break
    tree = cKDTree(section2d)
    refined = []
    for cost, k, a_mat, t2, _, _ in kept:
        a_mat, t2, cost = _icp2d(prof, tree, section2d, a_mat, t2)
        refined.append((cost, float(np.sqrt(abs(np.linalg.det(a_mat)))), a_mat, t2))
    refined.sort(key=lambda r: r[0])
    return refined[:top]


def _icp2d(prof: np.ndarray, tree: cKDTree, pts: np.ndarray, a_mat: np.ndarray, t2: np.ndarray,
           iters: int = 6) -> tuple[np.ndarray, np.ndarray, float]:
    """Refine u = A p + t (A = k * rotation [* mirror]) of the profile onto the section points."""
    k = float(np.sqrt(abs(np.linalg.det(a_mat))))
    mirror = np.sign(np.linalg.det(a_mat))
    rot = a_mat / k @ np.diag([1.0, mirror])
    base = prof * np.array([1.0, mirror])
    for _ in range(iters):
        u = base @ (k * rot).T + t2
        d, idx = tree.query(u)
        good = d < max(2.0 * np.median(d), 1e-9)
        src, dst = base[good], pts[idx[good]]
        if len(src) < 6:
            break
        sc, dc = src.mean(0), dst.mean(0)
        h = (dst - dc).T @ (src - sc)
        uu, sig, vt = np.linalg.svd(h)
        fix = np.diag([1.0, np.sign(np.linalg.det(uu @ vt))])
        spread = float(np.sum((src - sc) ** 2))
        k_new = float(np.trace(np.diag(sig) @ fix)) / spread if spread > 0 else 0.0
        if not k_new > 0:  # a degenerate section (all pairs on one point): keep the last map
            break
        rot, k = uu @ fix @ vt, k_new
        t2 = dc - k * rot @ sc
    u = base @ (k * rot).T + t2
    d, _ = tree.query(u)
    cost = float(np.minimum(d / k, _PROFILE_TRUNC_M).mean())
    return k * rot @ np.diag([1.0, mirror]), t2, cost


# ------------------------------------------------------------------------------------------ ICP
def _small_rotation(w: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(w).as_matrix()


_BOX_LO = np.array([-0.06, -0.11, -0.005])
_BOX_HI = np.array([0.06, 0.075, 0.1])


@lru_cache(maxsize=1)
def _reference_tree() -> cKDTree:
    return cKDTree(reference_face().core_points)


def _pairs(x: np.ndarray, tree: cKDTree, s: float, r: np.ndarray, t: np.ndarray, q: np.ndarray, back: int = _BACK_SAMPLES
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Point pairs in reference metres, both ways: (surface points z, reference points, their
    normals, is-forward). Forward: each reference point ``q`` and its nearest surface point;
    backward: each surface point inside the reference face's box and its nearest reference point."""
    ref = reference_face()
    y = ((q - t) @ r) / s
    _, idx = tree.query(y)
    z_f = s * x[idx] @ r.T + t
    _, qi = _reference_tree().query(q)  # q is a subset of the core points: their own normals
    z_all = s * x[:back] @ r.T + t  # the sample is in random order: its head is a uniform subset
    inbox = np.all((z_all > _BOX_LO) & (z_all < _BOX_HI), axis=1)
    z_b = z_all[inbox]
    if len(z_b) > len(q):
        z_b = z_b[:: int(np.ceil(len(z_b) / len(q)))]
    _, bi = _reference_tree().query(z_b)
    z = np.concatenate([z_f, z_b])
    qq = np.concatenate([q, ref.core_points[bi]])
    nn = np.concatenate([ref.core_normals[qi], ref.core_normals[bi]])
    fwd = np.concatenate([np.ones(len(z_f), bool), np.zeros(len(z_b), bool)])
    return z, qq, nn, fwd


def _icp(x: np.ndarray, tree: cKDTree, s: float, r: np.ndarray, t: np.ndarray, iters: int = 18,
         sub: int = 600) -> tuple[float, np.ndarray, np.ndarray]:
    """Refine the map z = s R x + t (normalised sample -> reference metres) by trimmed symmetric
    point-to-plane ICP with scale; residuals along the reference normals, in reference metres."""
    ref = reference_face()
    q = ref.core_points[:: max(1, len(ref.core_points) // sub)]
    thr = 0.03
    for _ in range(iters):
        z, qq, nq, _ = _pairs(x, tree, s, r, t, q)
        dist = np.linalg.norm(z - qq, axis=1)
        good = dist < min(thr, max(3.0 * np.median(dist), 0.002))
        if good.sum() < 20:
            break
        zg, qg, ng = z[good], qq[good], nq[good]
        zc = zg.mean(axis=0)
        rel = zg - zc
        e = np.einsum("ij,ij->i", zg - qg, ng)
        jac = np.concatenate([np.cross(rel, ng), np.einsum("ij,ij->i", rel, ng)[:, None], ng], 1)
        lhs = jac.T @ jac + 1e-6 * np.eye(7) * len(e)
        delta = np.linalg.solve(lhs, -jac.T @ e)
        rw = _small_rotation(delta[:3])
        g = 1.0 + delta[3]
        if not 0.5 < g < 2.0:
            break
        s, r, t = s * g, rw @ r, zc + g * rw @ (t - zc) + delta[4:]
        thr = max(thr * 0.8, 0.01)
    return s, r, t


def _score(x: np.ndarray, tree: cKDTree, s: float, r: np.ndarray, t: np.ndarray, every: int = 1
           ) -> tuple[float, float, float]:
    """(symmetric truncated mean distance m, forward inlier share, inlier RMS mm) of the fit, on every
    ``every``-th reference point (and a ``1 / every`` share of the backward pairs)."""
    z, qq, _, fwd = _pairs(x, tree, s, r, t, reference_face().core_points[::every], back=_BACK_SAMPLES // every)
    d = np.linalg.norm(z - qq, axis=1)
    df, db = d[fwd], d[~fwd]
    inl = df < _INLIER_M
    rms = float(np.sqrt(np.mean(df[inl] ** 2)) * 1000) if inl.any() else float("inf")
    back = float(np.minimum(db, _TRUNC_M).mean()) if len(db) else _TRUNC_M
    return 0.5 * (float(np.minimum(df, _TRUNC_M).mean()) + back), float(inl.mean()), rms


def _confidence(inliers: float | np.ndarray, margin: float | np.ndarray, prominence: float | np.ndarray, *,
                inlier_ramp: tuple[float, float] = _CONF_INLIERS, margin_m: float = _CONF_MARGIN_M) -> np.ndarray:
    """0-1 from the inlier share, the margin (m) over the best distinct alternative and the nose (m);
    elementwise on arrays (the calibration, ``benchmarks/align_calibrate.py``, tries other ramps)."""
    a = np.clip((np.asarray(inliers) - inlier_ramp[0]) / (inlier_ramp[1] - inlier_ramp[0]), 0.0, 1.0)
    b = np.clip(np.asarray(margin) / margin_m, 0.0, 1.0)
    c = np.clip((np.asarray(prominence) - 0.01) / 0.01, 0.0, 1.0)
    return a * b * c


# ------------------------------------------------------------------------------------------ main
def estimate_pose(vertices: np.ndarray, faces: np.ndarray | None = None, *, seed: int = 0) -> PoseFit:
    """The similarity that puts a face mesh (any units, rotation, position) into the model frame.

    Args:
        vertices: (V, 3) user-frame positions.
        faces: (F, 3) triangles, or None for a point cloud (normals from neighbourhoods).
        seed: sampling seed (the result is deterministic for a given seed).

    Returns:
        a :class:`PoseFit` (its ``confidence`` says whether to trust it).
    """
    t0 = time.perf_counter()
    v = np.asarray(vertices, dtype=np.float64)
    f = None if faces is None or len(faces) == 0 else np.asarray(faces, dtype=np.int64)
    rng = np.random.default_rng(seed)
    pts, _ = sample_surface(v, f, _SAMPLES, seed=seed)
    c0 = pts.mean(axis=0)
    r0 = float(np.sqrt(np.mean(np.sum((pts - c0) ** 2, axis=1))))
    if not r0 > 0:
        return PoseFit(1.0, np.eye(3), np.zeros(3), 0.0, 0.0, float("inf"), 0.0, 1.0, "degenerate")
    x = (pts - c0) / r0
    tree = cKDTree(x)
    planes = _symmetry_planes(x, tree, rng, keep=3)
    vn = (v - c0) / r0
    inits: list[tuple[float, np.ndarray, np.ndarray, str]] = []
    for n, d, _ in planes:
        e = _plane_basis(n)
        if f is not None:
            sec = plane_section(vn, f, n, d, 0.01)
        else:
            sec = x[np.abs(x @ n - d) < 0.02]
        if len(sec) < 20:
            continue
        o = n * d
        u = (sec - o) @ e
        for _, k, a_mat, t2 in _profile_candidates(u, rng, top=5):
            if not (np.isfinite(k) and k > 0 and np.isfinite(a_mat).all()):
                continue
            c_dir = e @ a_mat[:, 0] / k
            b_dir = e @ a_mat[:, 1] / k
            rot_fwd = np.stack([np.cross(b_dir, c_dir), b_dir, c_dir], 1)  # reference -> sample
            t_fwd = o + e @ t2
            inits.append((1.0 / k, rot_fwd.T, -rot_fwd.T @ t_fwd / k, "symmetry+profile+icp"))
    units = guess_units(v)
    if units.scale_to_metres is not None:
        # the pose the mesh already has (metres-like, y up, +z front), refined the same way
        s_m = units.scale_to_metres * r0
        nose_guess = reference_face().nose_tip
        front = x[np.argmax(x[:, 2])]
        inits.append((s_m, np.eye(3), units.scale_to_metres * c0, "kept+icp"))
        inits.append((s_m, np.eye(3), nose_guess - s_m * front, "kept+icp"))
    coarse = [_coarse(x, tree, s, r, t, method) for s, r, t, method in inits]
    coarse.sort(key=lambda q: q[0])
    swept: list[tuple] = []
    if coarse:
        # the best mirror plane is the reliable cue (1 degree off on full heads whose best profile
        # match lay on another plane): sweep the best hypothesis that lies on it
        on_plane = [q for q in coarse if planes and abs(q[2][0] @ planes[0][0]) > np.cos(np.radians(15))]
        swept = sorted(_sweep(x, tree, on_plane[0] if on_plane else coarse[0]), key=lambda q: q[0])
    # the symmetry plane fixes the face only up to a turn about the model x axis and a half turn
    # that mirrors it (front/back, up/down): start ICP from those variants of the best hypotheses too
    nose = reference_face().nose_tip
    for _, s, r, t, method in _distinct(coarse, 3):
        for name, flip in _VARIANTS:
            coarse.append(_coarse(x, tree, s, flip @ r, flip @ (t - nose) + nose, f"{method}+{name}"))
    coarse.sort(key=lambda q: q[0])
    # the sweep's best distinct turns join the refined set; they do not displace the others
    chosen = _distinct(coarse, _REFINED)
    chosen += [h for h in _distinct(swept, 3) if all(rotation_angle_deg(h[2], q[2]) > 10.0 for q in chosen)]
    fits = []
    for _, s, r, t, method in chosen:
        s, r, t = _icp(x, tree, s, r, t, iters=_REFINE_ITERS, sub=_REFINE_POINTS)
        cost, inl, rms = _score(x, tree, s, r, t)
        fits.append((cost, s, r, t, inl, rms, method))
    if not fits:
        return PoseFit(1.0, np.eye(3), np.zeros(3), 0.0, 0.0, float("inf"), 0.0, 1.0, "no-section",
                       seconds=time.perf_counter() - t0)
    fits.sort(key=lambda q: q[0])
    loops = [lp for lp in boundary_loops(f) if len(lp) >= 6] if f is not None else []
    best = best_by_cues(fits, x, v, f, loops, c0, r0, no_rival_m=_TRUNC_M)[0]
    # the turns of the best fit (upside down, turned round, head over) are the commonest near-ties:
    # fit each explicitly so that the margin below counts them
    for name, flip in _VARIANTS[:3]:
        r_v = flip @ best[2]
        if all(rotation_angle_deg(r_v, q[2]) > 12.0 for q in fits):
            s_v, r_v, t_v = _icp(x, tree, best[1], r_v, flip @ (best[3] - nose) + nose,
                                 iters=_REFINE_ITERS, sub=_REFINE_POINTS)
            cost_v, inl_v, rms_v = _score(x, tree, s_v, r_v, t_v)
            fits.append((cost_v, s_v, r_v, t_v, inl_v, rms_v, best[6] + f"+{name}"))
    best, margin, prominence, upright_gap = best_by_cues(fits, x, v, f, loops, c0, r0, lips=True, no_rival_m=_TRUNC_M)
    cost, s, r, t, inl, rms, method = best
    # z = s R (p - c0) / r0 + t  ->  model = (s / r0) R p + (t - (s / r0) R c0)
    scale = s / r0
    translation = t - scale * r @ c0
    sym = planes[0][2] if planes else 1.0
    u, _, vt = np.linalg.svd(r)
    rot = u @ vt
    return PoseFit(float(scale), rot, translation, float(_confidence(inl, margin, prominence)), inl, rms, float(margin), float(sym),
                   method, candidates=len(coarse) + len(swept), seconds=time.perf_counter() - t0,
                   details={"truncated_cost_mm": round(cost * 1000, 3),
                            "nose_prominence_mm": round(prominence * 1000, 2),
                            "upright_gap_mm": round(upright_gap * 1000, 3), "alternatives": len(fits)})


def _sweep(x: np.ndarray, tree: cKDTree, best: tuple, steps: int = _SWEEP_STEPS) -> list[tuple]:
    """Coarse fits of the best hypothesis turned about the model x axis (its mirror plane's normal)
    through the sample's centroid, every ``360 / steps`` degrees, as it is and upside down: the
    plane fixes the face only up to that turn, and the profile match sometimes picks a wrong one
    (a full Multiface head: the right pose was then never among the hypotheses)."""
    _, s, r, t, method = best
    out = []
    for k in range(steps):
        for name, flip in (("", np.eye(3)), ("+upside-down", _turn("z", 180))):
            if k == 0 and not name:
                continue
            turn = _turn("x", 360.0 * k / steps) @ flip
            out.append(_coarse(x, tree, s, turn @ r, t, f"{method}+sweep{360 * k // steps}{name}", quick=True))
    return out


def _coarse(x: np.ndarray, tree: cKDTree, s: float, r: np.ndarray, t: np.ndarray, method: str,
            quick: bool = False) -> tuple:
    """A few ICP steps and the truncated cost; ``quick`` (the sweep's many turns) on a third of the points."""
    s, r, t = _icp(x, tree, s, r, t, iters=3 if quick else 4, sub=150 if quick else 200)
    return (_score(x, tree, s, r, t, every=3 if quick else 1)[0], s, r, t, method)


def _distinct(hyps: list[tuple], count: int, min_deg: float = 30.0, min_shift_m: float = _DISTINCT_SHIFT_M
               ) -> list[tuple]:
    """The first ``count`` of the sorted hypotheses that differ from every one kept before by ``min_deg``
    in rotation or by ``min_shift_m`` in where they put the sample's centroid (reference metres): a fit
    slid down the face by a nose's height (the nose on the upper lip) can have nearly the right rotation
    and a lower coarse cost than the right fit, and must not hide it."""
    out: list[tuple] = []
    for h in hyps:
        if all(rotation_angle_deg(h[2], q[2]) > min_deg or float(np.linalg.norm(h[3] - q[3])) > min_shift_m
               for q in out):
            out.append(h)
        if len(out) == count:
            break
    return out


def fit_landmarks(points: np.ndarray, ibug_ids: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, float]:
    """Similarity (scale, R, t, RMS residual m) mapping user landmark points onto the reference face's.

    Args:
        points: (K, 3) user-frame positions of iBUG-68 landmarks ``ibug_ids`` (K,); only the ids the
            reference face has are used (at least 4 of them, not all on a line).
    """
    ref = reference_face()
    ids = np.asarray(ibug_ids, dtype=np.int64)
    keep = np.isin(ids, ref.landmark_ids)
    if keep.sum() < 4:
        from scantalk.errors import MeshError

        raise MeshError(f"a landmark fit needs at least 4 of the iBUG-68 landmarks {ref.landmark_ids.tolist()}")
    src = np.asarray(points, dtype=np.float64)[keep]
    dst = np.stack([ref.landmark(int(i)) for i in ids[keep]])
    sc, dc = src.mean(0), dst.mean(0)
    a, b = src - sc, dst - dc
    u, sig, vt = np.linalg.svd(b.T @ a)
    dfix = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    r = u @ dfix @ vt
    s = float(np.trace(np.diag(sig) @ dfix) / np.sum(a ** 2))
    t = dc - s * r @ sc
    res = float(np.sqrt(np.mean(np.sum((s * src @ r.T + t - dst) ** 2, axis=1))))
    return s, r, t, res


