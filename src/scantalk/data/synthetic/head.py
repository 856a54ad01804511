"""A procedural face generator of our own: a parametric face mask with a mouth slit.

``procedural_head(seed, resolution, triangulation)`` returns a :class:`~scantalk.geometry.mesh.Mesh`
in the VOCA frame (metres, centred, y up, looking +z): an open face mask about 0.24 m tall,
with a nose, brow ridge, eye sockets, cheeks, chin and lips, and a mouth slit at y ~ -0.045 that
is a real opening (the upper- and lower-lip vertices along it are separate, so the mesh has a
mouth boundary loop, as FLAME and BIWI meshes do). The lips rest slightly apart (~2 mm).

The surface is a map (u, v) in [-1, 1]^2 -> R^3; the triangulation of the parameter domain is one of
:data:`TRIANGULATIONS`: regular grids with different diagonal patterns, a jittered grid
re-triangulated by Delaunay, or random points with Delaunay. Everything is deterministic from
``seed`` (identity) and ``triangulation_seed`` (the random triangulations).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np
from scipy.spatial import Delaunay

from scantalk.data.synthetic.rig import locate_mouth
from scantalk.errors import ConfigError
from scantalk.geometry.mesh import Mesh
from scantalk.geometry.topology import boundary_loops

#: the supported triangulations of the parameter domain
TRIANGULATIONS: tuple[str, ...] = ("grid", "grid-alt", "grid-random", "jitter", "random")

_THETA_MAX = 1.75  # azimuth half-range of the mask (rad, ~100 deg)
_Y_BOT, _Y_TOP = -0.125, 0.115


@dataclass(frozen=True)
class HeadParams:
    """Identity parameters of a procedural head (metres unless stated)."""

    width: float = 0.075        # half-width of the head at the cheekbones
    depth: float = 0.085        # half-depth (front-back) of the head
    jaw_width: float = 0.85     # width of the jaw relative to the cheekbones (0-1)
    chin_y: float = -0.095      # height of the chin point
    chin: float = 0.008         # chin prominence
    nose_length: float = 0.024  # how far the nose tip stands out
    nose_width: float = 0.013   # half-width of the nose
    nose_y: float = -0.012      # height of the nose tip
    brow: float = 0.007         # brow ridge prominence
    eye_depth: float = 0.009    # depth of the eye sockets
    eye_x: float = 0.032        # half-distance between the eyes
    cheek: float = 0.006        # cheek fullness
    mouth_y: float = -0.045     # height of the mouth slit
    mouth_width: float = 0.026  # half-width of the mouth
    lip_thickness: float = 0.007  # lip protrusion
    lip_gap: float = 0.0022     # opening between the lips at rest (at the centre)

    @staticmethod
    def random(seed: int) -> "HeadParams":
        """An identity drawn from ``seed`` (seed 0 gives the default face)."""
        if seed == 0:
            return HeadParams()
        rng = np.random.default_rng([seed, 7])
        base = HeadParams()
        spread = {
            "width": 0.008, "depth": 0.008, "jaw_width": 0.08, "chin_y": 0.007, "chin": 0.004,
            "nose_length": 0.006, "nose_width": 0.003, "nose_y": 0.005, "brow": 0.003, "eye_depth": 0.003,
            "eye_x": 0.003, "cheek": 0.003, "mouth_y": 0.004, "mouth_width": 0.003, "lip_thickness": 0.002,
            "lip_gap": 0.0006,
        }
        values = {}
        for f in fields(HeadParams):
            v = getattr(base, f.name) + spread[f.name] * float(np.clip(rng.normal(), -2.0, 2.0))
            values[f.name] = v
        return HeadParams(**values)

    def to_json(self) -> dict:
        return {k: round(float(v), 6) for k, v in asdict(self).items()}


def _grid_counts(resolution: int) -> tuple[int, int]:
    if resolution < 200:
        raise ConfigError(f"procedural_head: resolution must be >= 200 vertices, got {resolution}")
    aspect = (2 * _THETA_MAX * 0.08) / (_Y_TOP - _Y_BOT)  # width / height of the mask in metres
    nv = int(round(np.sqrt(resolution / aspect)))
    nu = int(round(resolution / nv))
    return max(nu | 1, 11), max(nv, 11)


def _domain(params: HeadParams, resolution: int, triangulation: str, rng: np.random.Generator):
    """Points (N, 2) in (u, v), triangles (F, 3), and the ordered indices of the slit points."""
    nu, nv = _grid_counts(resolution)
    vm = 2.0 * (params.mouth_y - _Y_BOT) / (_Y_TOP - _Y_BOT) - 1.0  # slit height in v
    a_mouth = _half_width(np.array([params.mouth_y]), params)[0]
    um = float(np.arcsin(min(params.mouth_width / a_mouth, 0.95)) / _THETA_MAX)  # slit half-length in u
    du, dv = 2.0 / (nu - 1), 2.0 / (nv - 1)
    # metric scale of the domain, used for Delaunay so that triangles are well shaped in 3D
    sx, sy = _THETA_MAX * 0.08, (_Y_TOP - _Y_BOT) / 2.0
    if triangulation.startswith("grid"):
        # put a grid row exactly on the slit line
        rows_below = int(round((vm + 1.0) / dv))
        vs = np.concatenate([np.linspace(-1.0, vm, rows_below + 1), np.linspace(vm, 1.0, nv - rows_below)[1:]])
        us = np.linspace(-1.0, 1.0, nu)
        gu, gv = np.meshgrid(us, vs, indexing="xy")
        pts = np.stack([gu.ravel(), gv.ravel()], 1)
        idx = np.arange(len(pts)).reshape(len(vs), nu)
        a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
        if triangulation == "grid":
            flip = np.zeros(a.shape, bool)
        elif triangulation == "grid-alt":
            ii, jj = np.meshgrid(np.arange(a.shape[1]), np.arange(a.shape[0]), indexing="xy")
            flip = ((ii + jj) % 2) == 1
        else:
            flip = rng.random(a.shape) < 0.5
        t1 = np.where(flip[..., None], np.stack([a, b, d], -1), np.stack([a, b, c], -1))
        t2 = np.where(flip[..., None], np.stack([b, c, d], -1), np.stack([a, c, d], -1))
        tris = np.concatenate([t1.reshape(-1, 3), t2.reshape(-1, 3)])
        row = rows_below
        cols = np.nonzero(np.abs(us) <= um + 1e-12)[0]
        slit = idx[row, cols]
        return pts, tris, slit
    # Delaunay variants: slit points densely on the line, a clear band around it
    n_slit = max(int(np.ceil(2 * um / du * 1.5)), 6)
    slit_u = np.linspace(-um, um, n_slit + 1)
    h = (slit_u[1] - slit_u[0]) * sx  # metric spacing along the slit
    if triangulation == "jitter":
        gu, gv = np.meshgrid(np.linspace(-1, 1, nu), np.linspace(-1, 1, nv), indexing="xy")
        pts = np.stack([gu.ravel(), gv.ravel()], 1)
        interior = (np.abs(pts[:, 0]) < 1 - 1e-9) & (np.abs(pts[:, 1]) < 1 - 1e-9)
        jit = rng.uniform(-0.35, 0.35, pts.shape) * np.array([du, dv])
        pts = np.where(interior[:, None], pts + jit, pts)
    elif triangulation == "random":
        n_int = max(resolution - 2 * (nu + nv), 50)
        # stratified random points (no two too close), plus the domain boundary
        k = int(np.ceil(np.sqrt(n_int)))
        cu, cv = np.meshgrid((np.arange(k) + 0.5) / k, (np.arange(k) + 0.5) / k, indexing="xy")
        cells = np.stack([cu.ravel(), cv.ravel()], 1)[: n_int]
        pts = (cells + rng.uniform(-0.45, 0.45, cells.shape) / k) * 2.0 - 1.0
        pts = pts[(np.abs(pts[:, 0]) < 1 - 0.3 / k) & (np.abs(pts[:, 1]) < 1 - 0.3 / k)]
        bu = np.linspace(-1, 1, nu)
        bv = np.linspace(-1, 1, nv)[1:-1]
        border = np.concatenate([np.stack([bu, -np.ones_like(bu)], 1), np.stack([bu, np.ones_like(bu)], 1),
                                 np.stack([-np.ones_like(bv), bv], 1), np.stack([np.ones_like(bv), bv], 1)])
        pts = np.concatenate([border, pts])
    else:
        raise ConfigError(f"procedural_head: triangulation must be one of {TRIANGULATIONS}, got {triangulation!r}")
    metric = pts * np.array([sx, sy])
    slit_pts = np.stack([slit_u, np.full_like(slit_u, vm)], 1)
    slit_metric = slit_pts * np.array([sx, sy])
    # clear a band of half-width 0.6 h around the slit (and discs around its ends)
    dx = np.clip(metric[:, 0], slit_metric[0, 0], slit_metric[-1, 0]) - metric[:, 0]
    dist = np.hypot(dx, metric[:, 1] - slit_metric[0, 1])
    keep = dist > 0.6 * h
    pts = np.concatenate([pts[keep], slit_pts])
    slit = np.arange(len(pts) - len(slit_pts), len(pts))
    tri = Delaunay(pts * np.array([sx, sy]))
    return pts, tri.simplices.astype(np.int64), slit


def _half_width(y: np.ndarray, p: HeadParams) -> np.ndarray:
    """Half-width a(y) of the head cross-section at height y (m): narrower at the jaw and the crown."""
    top = np.clip((y - 0.02) / 0.14, 0.0, 1.0)
    crown = np.sqrt(np.clip(1.0 - 0.55 * top ** 2, 0.05, 1.0))
    jaw_t = np.clip((0.0 - y) / (0.0 - p.chin_y), 0.0, 1.2)
    jaw = 1.0 - (1.0 - p.jaw_width) * jaw_t ** 1.5 - 0.35 * np.clip(jaw_t - 1.0, 0.0, None)
    return p.width * crown * jaw


def _half_depth(y: np.ndarray, p: HeadParams) -> np.ndarray:
    """Half-depth b(y) (m): the face recedes under the chin."""
    under = np.clip((p.chin_y - y) / 0.03, 0.0, 1.0)
    return p.depth * (1.0 - 0.28 * under ** 1.5)


def _surface(pts: np.ndarray, side: np.ndarray, p: HeadParams) -> np.ndarray:
    """(u, v) -> (x, y, z) in metres; ``side`` = +1 for upper-lip slit copies, -1 lower, 0 elsewhere."""
    u, v = pts[:, 0], pts[:, 1]
    theta = u * _THETA_MAX
    y = _Y_BOT + (v + 1.0) * 0.5 * (_Y_TOP - _Y_BOT)
    a, b = _half_width(y, p), _half_depth(y, p)
    x = a * np.sin(theta)
    front = np.clip(np.cos(theta), 0.0, None)
    z = b * np.cos(theta) - 0.03

    def g(cx, cy, sx_, sy_):
        return np.exp(-(((x - cx) / sx_) ** 2) - ((y - cy) / sy_) ** 2)

    my = p.mouth_y
    # the lips rest apart: the upper side of the mouth region moves up, the lower down
    rel = np.clip(1.0 - (x / (p.mouth_width * 1.05)) ** 2, 0.0, None)
    above = np.where(side != 0, side > 0, y > my)
    falloff = np.exp(-(((y - my) / 0.012) ** 2))
    y = y + np.where(above, 1.0, -1.0) * 0.5 * p.lip_gap * rel * falloff
    bump = (
        p.nose_length * g(0.0, p.nose_y, p.nose_width, 0.018) ** 1.5
        + 0.6 * p.nose_length * g(0.0, p.nose_y + 0.03, 0.6 * p.nose_width, 0.02)  # nose bridge
        + p.brow * (g(p.eye_x, 0.04, 0.025, 0.008) + g(-p.eye_x, 0.04, 0.025, 0.008))
        - p.eye_depth * (g(p.eye_x, 0.022, 0.014, 0.009) + g(-p.eye_x, 0.022, 0.014, 0.009))
        + p.cheek * (g(0.045, -0.02, 0.02, 0.025) + g(-0.045, -0.02, 0.02, 0.025))
        + p.chin * g(0.0, p.chin_y + 0.012, 0.02, 0.012)
        + p.lip_thickness * g(0.0, my + 0.006, p.mouth_width * 0.9, 0.006)
        + 0.9 * p.lip_thickness * g(0.0, my - 0.007, p.mouth_width * 0.8, 0.007)
        + 0.5 * p.lip_thickness * g(0.0, my, p.mouth_width * 1.3, 0.02)  # muzzle
        - 0.35 * p.lip_thickness * g(0.0, my, p.mouth_width * 0.95, 0.0022)  # the lips curl in at the slit
        - 0.004 * g(0.0, my - 0.02, 0.012, 0.006)  # groove under the lower lip
    )
    z = z + bump * front
    return np.stack([x, y, z], 1)


def procedural_head(seed: int = 0, resolution: int = 4000, triangulation: str = "grid", *,
                    params: HeadParams | None = None, triangulation_seed: int | None = None,
                    mouth_opening: bool = True) -> Mesh:
    """A procedural face mask with a mouth opening, in the VOCA frame (metres).

    Args:
        seed: identity seed (``HeadParams.random(seed)``; 0 = the default face).
        resolution: approximate vertex count (>= 200).
        triangulation: one of :data:`TRIANGULATIONS`.
        params: explicit identity parameters (override ``seed``).
        triangulation_seed: seed of the random triangulations (default: ``seed``).
        mouth_opening: False keeps the lips joined along the slit line (no mouth boundary loop, like
            scans with closed lips); the rest pose is then closed.

    Returns:
        a :class:`Mesh` with (V, 3) float64 vertices and (F, 3) int64 faces, oriented with normals
        pointing out of the face (+z at the front); the mouth slit is a boundary loop.
    """
    if triangulation not in TRIANGULATIONS:
        raise ConfigError(f"procedural_head: triangulation must be one of {TRIANGULATIONS}, got {triangulation!r}")
    p = params or HeadParams.random(seed)
    rng = np.random.default_rng([seed if triangulation_seed is None else triangulation_seed, 11])
    pts, tris, slit = _domain(p, resolution, triangulation, rng)
    # orient every triangle counter-clockwise in (u, v) (-> normals +z at the front); drop slivers
    e1, e2 = pts[tris[:, 1]] - pts[tris[:, 0]], pts[tris[:, 2]] - pts[tris[:, 0]]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    tris = tris[np.abs(area) > 1e-12]
    area = area[np.abs(area) > 1e-12]
    tris = np.where((area < 0)[:, None], tris[:, [0, 2, 1]], tris)
    # open the slit: the interior slit points get a lower-lip copy used by the triangles below
    inner = slit[1:-1] if mouth_opening else slit[:0]
    if not mouth_opening:
        p = HeadParams(**{**asdict(p), "lip_gap": 0.0})
    n = len(pts)
    copy_of = np.full(n, -1, dtype=np.int64)
    copy_of[inner] = n + np.arange(len(inner))
    vm = pts[slit[0], 1]
    centroid_v = pts[tris, 1].mean(axis=1)
    below = centroid_v < vm
    on_inner = copy_of[tris] >= 0
    tris = np.where(on_inner & below[:, None], copy_of[tris], tris)
    all_pts = np.concatenate([pts, pts[inner]])
    side = np.zeros(len(all_pts), dtype=np.int64)
    side[inner] = 1
    side[n:] = -1
    verts = _surface(all_pts, side, p)
    # drop unreferenced points (a Delaunay band can leave none, but be safe) and renumber
    used = np.zeros(len(verts), bool)
    used[tris.ravel()] = True
    remap = np.cumsum(used) - 1
    return Mesh(verts[used], remap[tris].astype(np.int64))


def head_mouth_info(mesh: Mesh) -> dict:
    """Where the mouth of a procedural head is, from its geometry (for tests and the rig's hints)."""

    return locate_mouth(mesh).to_json()


#: iBUG-68 landmark ids given by :func:`reference_face_arrays` (0-based; 48-67 are the mouth)
REFERENCE_LANDMARKS: tuple[int, ...] = (8, 30, 36, 39, 42, 45, 48, 51, 54, 57, 62, 66)


def reference_face_arrays(resolution: int = 12000, core_points: int = 1500) -> dict[str, np.ndarray]:
    """The reference face the pose fit registers scans to: our default procedural head (seed 0).

    Returns float64 arrays in the model frame (metres, y up, looking +z): ``core_points`` /
    ``core_normals`` (N, 3), area-uniform samples of the central face (|x| < 6 cm, chin to
    forehead, front-facing); ``profile`` (M, 2) the mid-sagittal section as (z, y) every 2 mm;
    ``landmark_ids`` (K,) iBUG-68 ids and ``landmarks`` (K, 3) their positions; ``nose_tip`` (3,).
    ``scantalk.geometry.face`` reads them from ``assets/reference_face.npz``, written by
    ``scripts/make_reference_face.py`` (geometry does not import the data layer).
    """
    from scantalk.geometry.face.reference import core_triangles
    from scantalk.geometry.face.surface import plane_section, sample_surface

    p = HeadParams()
    mesh = procedural_head(0, resolution)
    v, f = mesh.vertices, mesh.faces
    core = core_triangles(v, f)
    pts, nrm = sample_surface(v, f[core], core_points, seed=0)
    section = plane_section(v, f, np.array([1.0, 0.0, 0.0]), 0.0, 0.0005)
    section = section[(section[:, 1] > -0.115) & (section[:, 1] < 0.105)]
    ys = np.arange(-0.114, 0.104, 0.002)
    order = np.argsort(section[:, 1])
    zs = np.interp(ys, section[order, 1], section[order, 2])
    front = v[:, 2] > 0.0
    nose = v[np.argmax(v[:, 2])]

    def near(x: float, y: float) -> np.ndarray:
        cand = np.flatnonzero(front)
        return v[cand[np.argmin((v[cand, 0] - x) ** 2 + (v[cand, 1] - y) ** 2)]]

    loops = [lp for lp in boundary_loops(f) if np.ptp(v[lp, 0]) < 0.1]
    slit = v[loops[0]]
    corner_l, corner_r = slit[np.argmin(slit[:, 0])], slit[np.argmax(slit[:, 0])]
    mid = slit[np.abs(slit[:, 0]) < 0.002]
    upper_c, lower_c = mid[np.argmax(mid[:, 1])], mid[np.argmin(mid[:, 1])]
    ex, ey = p.eye_x, 0.022
    lm = {8: near(0.0, p.chin_y), 30: nose, 36: near(-(ex + 0.014), ey), 39: near(-(ex - 0.012), ey),
          42: near(ex - 0.012, ey), 45: near(ex + 0.014, ey), 48: corner_l, 51: near(0.0, p.mouth_y + 0.006),
          54: corner_r, 57: near(0.0, p.mouth_y - 0.007), 62: upper_c, 66: lower_c}
    ids = np.asarray(REFERENCE_LANDMARKS, dtype=np.int64)
    return {"core_points": pts, "core_normals": nrm, "profile": np.stack([zs, ys], 1),
            "landmark_ids": ids, "landmarks": np.stack([lm[int(i)] for i in ids]), "nose_tip": nose}


def sculpted_bust(seed: int = 0, resolution: int = 4000, triangulation: str = "grid") -> Mesh:
    """A procedural head whose mask rim is capped by a fan to a point 6 cm behind it, so that its
    ONLY boundary loop is the mouth slit (like a sculpted bust with an open mouth)."""
    head = procedural_head(seed, resolution, triangulation)
    v, f = head.vertices, head.faces
    rim = max(boundary_loops(f), key=len)
    directed = set(zip(f.reshape(-1).tolist(), f[:, [1, 2, 0]].reshape(-1).tolist()))
    apex = len(v)
    a, b = rim, np.roll(rim, -1)
    forward = np.array([(int(x), int(y)) in directed for x, y in zip(a, b)])
    cap = np.where(forward[:, None], np.stack([b, a, np.full_like(a, apex)], 1),
                   np.stack([a, b, np.full_like(a, apex)], 1))
    centre = v[rim].mean(axis=0) + np.array([0.0, 0.0, -0.06])
    return Mesh(np.concatenate([v, centre[None]]), np.concatenate([f, cap]).astype(np.int64))
