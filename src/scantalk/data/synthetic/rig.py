"""A procedural mouth rig for ANY face mesh in the VOCA frame (metres, centred, y up, +z front).

``FaceRig.build(mesh)`` locates the mouth and precomputes smooth weight fields on the surface;
``rig.displacements(tracks)`` turns (T, 5) articulation tracks (see ``articulation.PARAMS``) into
(T, V, 3) float32 vertex displacements in metres.

Mouth location (:func:`locate_mouth`) is the face module's
(:func:`scantalk.geometry.face.features.locate_mouth`: the opening loop, landmarks, or the lip
contact line), the same finder ``inspect`` and the animation pipeline use. The lips'
contact curves (:func:`_contact_arcs`) are where they meet seen from the front: the rims on masks,
the visible lip edges on FLAME, whose opening loop lies inside the mouth behind rolled-in lips.

Weight fields (sparse solves with the robust Laplacian L and lumped mass M of the surface):
- jaw: a harmonic field (Dirichlet: 1 on the lower lip and the chin, 0 on the upper lip, the
  upper face, the back of the head and the low neck); because the mouth opening cuts the surface
  the lower lip follows the jaw while the upper lip stays, and the field blends smoothly at the
  mouth corners and cheeks;
- upper lip / lower lip / mouth area: screened-Poisson fields (L + M / sigma^2) w = 0 with w = 1 on
  the contact curve (the loop for the mouth area), which decay like exp(-geodesic distance / sigma)
  and are exactly 1 on the lips.

Deformations per frame: jaw rotation about a left-right axis near the ears (up to ~0.12 rad,
~1.2-1.5 cm at the chin), lip rounding (protrusion + narrowing), spreading (corners out),
lower-lip tuck (f/v), and closure: the two contact curves move to their common mid-curve, so the
lips meet at lip_close = 1. The upper head does not move.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

from scantalk.errors import MeshError
from scantalk.geometry.face.features import MouthFrame
from scantalk.geometry.face.features import locate_mouth as _locate_mouth
from scantalk.geometry.face.surface import vertex_normals as _vertex_normals
from scantalk.geometry.mesh import Mesh
from scantalk.geometry.topology import boundary_loops

# rig constants (metres / radians)
JAW_MAX_ANGLE = 0.12
PIVOT_UP = 0.025      # the jaw axis is this far above the mouth ...
PIVOT_BACK = 0.085    # ... and this far behind it
LIP_SIGMA = 0.35      # lip fields decay over this fraction of the mouth half-width
MOUTH_SIGMA = 0.75    # mouth-area field decay, fraction of the mouth half-width
TUCK_MAX_RISE = 0.005  # the f/v lower-lip rise is at most this (m)


def locate_mouth(mesh: Mesh, landmarks68: np.ndarray | None = None) -> MouthFrame:
    """Find the mouth of a face mesh in the VOCA frame (:func:`scantalk.geometry.face.features.locate_mouth`).

    Raises:
        MeshError: point clouds, or meshes where no mouth can be found.
    """
    if mesh.is_point_cloud:
        raise MeshError(f"{mesh.name}: the rig needs a triangle mesh, got a point cloud")
    return _locate_mouth(mesh.vertices, mesh.faces, landmarks68, name=mesh.name)


def _contact_arcs(mesh: Mesh, mouth: MouthFrame, w_jaw: np.ndarray, w_mouth: np.ndarray,
                  s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the lips meet, seen from the front: per lateral bin, the lowest front-facing vertex of the
    upper lip and the highest of the lower lip.

    On meshes whose opening loop is the lip rim (procedural heads, BIWI) these are the rim vertices;
    on meshes whose loop lies inside the mouth behind rolled-in lips (FLAME) they are the visible lip
    edges, which is where closure must make the lips meet. Falls back to the loop arcs per bin.
    """
    v = mesh.vertices
    n = _vertex_normals(v, mesh.faces)
    loop_z = float(min(v[mouth.upper, 2].min(), v[mouth.lower, 2].min()))
    near = (np.abs(s) < 0.95) & (w_mouth > 0.2) & (v[:, 2] > loop_z - 0.003) & (n[:, 2] > 0.25)
    near &= np.abs(v[:, 1] - mouth.centre[1]) < 0.6 * mouth.half_width
    nb = int(np.clip(min(len(mouth.upper), len(mouth.lower)), 3, 24))
    edges = np.linspace(-0.95, 0.95, nb + 1)
    out_u, out_l = [], []
    for k in range(nb):
        inbin = near & (s >= edges[k]) & (s < edges[k + 1])
        up = np.nonzero(inbin & (w_jaw < 0.5))[0]
        lo = np.nonzero(inbin & (w_jaw >= 0.5))[0]
        arc_u = mouth.upper[(s[mouth.upper] >= edges[k]) & (s[mouth.upper] < edges[k + 1])]
        arc_l = mouth.lower[(s[mouth.lower] >= edges[k]) & (s[mouth.lower] < edges[k + 1])]
        cand_u = up if len(up) else arc_u
        cand_l = lo if len(lo) else arc_l
        if len(cand_u) and len(cand_l):
            out_u.append(int(cand_u[np.argmin(v[cand_u, 1])]))
            out_l.append(int(cand_l[np.argmax(v[cand_l, 1])]))
    if len(out_u) < 3:
        return mouth.upper, mouth.lower
    cu = np.unique(np.asarray(out_u, dtype=np.int64))
    cl = np.unique(np.asarray(out_l, dtype=np.int64))
    return cu[np.argsort(s[cu], kind="stable")], cl[np.argsort(s[cl], kind="stable")]


def _laplacian(mesh: Mesh) -> tuple[sp.csr_matrix, np.ndarray]:
    """Robust (tufted-cover) cotan Laplacian L (V,V) PSD and lumped mass (V,) for any triangle mesh."""
    import robust_laplacian

    f = mesh.faces
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    if len(f) == 0:
        raise MeshError(f"{mesh.name}: every face is degenerate")
    L, M = robust_laplacian.mesh_laplacian(np.ascontiguousarray(mesh.vertices), np.ascontiguousarray(f))
    mass = np.asarray(M.diagonal(), dtype=np.float64)
    mass = np.where(mass > 0, mass, max(float(mass[mass > 0].min()) if (mass > 0).any() else 1e-12, 1e-12))
    return sp.csr_matrix(L, dtype=np.float64), mass


def _dirichlet(L: sp.csr_matrix, mass: np.ndarray, screen: float, fixed: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Solve (L + screen * M) w = 0 on free vertices with w[fixed] = values: (V,) float64."""
    n = L.shape[0]
    A = (L + sp.diags(screen * mass)).tocsr()
    is_fixed = np.zeros(n, bool)
    is_fixed[fixed] = True
    w = np.zeros(n)
    w[fixed] = values
    free = np.nonzero(~is_fixed)[0]
    if len(free) == 0:
        return w
    A_ff = A[free][:, free].tocsc()
    rhs = -(A[free][:, is_fixed] @ w[is_fixed])
    w[free] = spsolve(A_ff, rhs)
    return np.clip(w, 0.0, 1.0)


def _interp_matrix(s_query: np.ndarray, s_nodes: np.ndarray) -> sp.csr_matrix:
    """(Q, N) sparse linear-interpolation matrix from sorted nodes s_nodes to s_query (clamped)."""
    q = np.clip(s_query, s_nodes[0], s_nodes[-1])
    n = len(s_nodes)
    if n == 1:
        return sp.csr_matrix((np.ones(len(q)), (np.arange(len(q)), np.zeros(len(q), int))), shape=(len(q), 1))
    j = np.clip(np.searchsorted(s_nodes, q, side="right") - 1, 0, n - 2)
    span = s_nodes[j + 1] - s_nodes[j]
    t = np.where(span > 0, (q - s_nodes[j]) / np.where(span > 0, span, 1.0), 0.0)
    rows = np.repeat(np.arange(len(q)), 2)
    cols = np.stack([j, j + 1], 1).ravel()
    vals = np.stack([1 - t, t], 1).ravel()
    return sp.csr_matrix((vals, (rows, cols)), shape=(len(q), n))


@dataclass
class FaceRig:
    """Precomputed rig of one mesh (see the module docstring). Build it with :meth:`build`."""

    rest: np.ndarray           # (V, 3) float64 neutral vertices
    mouth: MouthFrame
    w_jaw: np.ndarray          # (V,) in [0, 1]
    w_upper: np.ndarray        # (V,) upper-lip field, 1 on the upper arc
    w_lower: np.ndarray        # (V,) lower-lip field, 1 on the lower arc
    w_mouth: np.ndarray        # (V,) mouth-area field
    pivot: np.ndarray          # (3,) a point on the jaw axis (the axis is x)
    s: np.ndarray              # (V,) lateral coordinate, -1 / +1 at the corners
    interp_upper: sp.csr_matrix  # (V, n_upper) interpolation of contact-arc values at each vertex's s
    interp_lower: sp.csr_matrix  # (V, n_lower)
    contact_upper: np.ndarray  # (n_upper,) where the upper lip meets the lower one, left to right
    contact_lower: np.ndarray  # (n_lower,)

    @staticmethod
    def build(mesh: Mesh, *, landmarks68: np.ndarray | None = None, mouth: MouthFrame | None = None) -> "FaceRig":
        """Locate the mouth of ``mesh`` and compute the weight fields (float64)."""
        if mesh.is_point_cloud:
            raise MeshError(f"{mesh.name}: the rig needs a triangle mesh, got a point cloud")
        v = mesh.vertices
        mouth = mouth or locate_mouth(mesh, landmarks68)
        c, hw = mouth.centre, mouth.half_width
        L, mass = _laplacian(mesh)
        pivot = c + np.array([0.0, PIVOT_UP, -PIVOT_BACK])
        rel = v - c
        # jaw field: harmonic with Dirichlet constraints
        lower_set = mouth.lower if mouth.has_opening else np.zeros(0, np.int64)
        upper_set = mouth.upper if mouth.has_opening else np.zeros(0, np.int64)
        chin = (rel[:, 1] < -0.035) & (rel[:, 1] > -0.065) & (rel[:, 2] > -0.045) & (np.abs(rel[:, 0]) < 1.4 * hw)
        still = (rel[:, 1] > 0.04) | (v[:, 2] < pivot[2] - 0.01) | (rel[:, 1] < -0.11)
        if not mouth.has_opening:
            # no opening: tear nothing; the band just below the lip line follows the jaw
            below = (rel[:, 1] < -0.004) & (rel[:, 1] > -0.012) & (np.abs(rel[:, 0]) < 0.8 * hw) & (rel[:, 2] > -0.02)
            above = (rel[:, 1] > 0.004) & (rel[:, 1] < 0.012) & (np.abs(rel[:, 0]) < 0.8 * hw) & (rel[:, 2] > -0.02)
            chin |= below
            still |= above
        still &= ~chin
        fixed_one = np.union1d(np.nonzero(chin)[0], lower_set)
        fixed_zero = np.setdiff1d(np.union1d(np.nonzero(still)[0], upper_set), fixed_one)
        fixed = np.concatenate([fixed_one, fixed_zero])
        vals = np.concatenate([np.ones(len(fixed_one)), np.zeros(len(fixed_zero))])
        w_jaw = _dirichlet(L, mass, 1.0, fixed, vals)  # screening 1/m^2: ~harmonic, fixes floating islands
        # lip fields
        sig_l = max(LIP_SIGMA * hw, 1e-3)
        sig_m = max(MOUTH_SIGMA * hw, 2e-3)
        arcs = np.unique(np.concatenate([mouth.upper, mouth.lower, np.asarray(mouth.corners)]))
        w_mouth = _dirichlet(L, mass, 1.0 / sig_m ** 2, arcs, np.ones(len(arcs)))
        w_mouth = w_mouth * np.clip((0.035 - rel[:, 1]) / 0.015, 0.0, 1.0)  # nothing above the nose
        s = rel[:, 0] / hw
        if mouth.has_opening:
            cu, cl = _contact_arcs(mesh, mouth, w_jaw, w_mouth, s)
        else:
            cu, cl = mouth.upper, mouth.lower
        w_upper = _dirichlet(L, mass, 1.0 / sig_l ** 2, cu, np.ones(len(cu)))
        w_lower = _dirichlet(L, mass, 1.0 / sig_l ** 2, cl, np.ones(len(cl)))
        if mouth.has_opening:
            # keep each lip field on its own side of the mouth
            w_upper = w_upper * (1.0 - w_jaw)
            w_lower = w_lower * w_jaw
            w_upper[cu] = 1.0
            w_lower[cl] = 1.0
        else:
            side = np.clip(0.5 + rel[:, 1] / 0.008, 0.0, 1.0)
            w_upper = w_upper * side
            w_lower = w_lower * (1.0 - side)
        return FaceRig(v.copy(), mouth, w_jaw, w_upper, w_lower, w_mouth, pivot, s,
                       _interp_matrix(s, s[cu]), _interp_matrix(s, s[cl]), cu, cl)

    @property
    def num_vertices(self) -> int:
        return int(self.rest.shape[0])

    def displacements(self, tracks: np.ndarray) -> np.ndarray:
        """(T, 5) tracks in [0, 1] -> (T, V, 3) float32 displacements (metres) from the rest pose."""
        tr = np.asarray(tracks, dtype=np.float64)
        if tr.ndim != 2 or tr.shape[1] != 5:
            raise MeshError(f"rig: tracks must be (T, 5), got {tr.shape}")
        return self._displace(tr).astype(np.float32)

    def _displace(self, tr: np.ndarray) -> np.ndarray:
        v = self.rest
        c, hw = self.mouth.centre, self.mouth.half_width
        jaw, close, rnd, spread, tuck = (tr[:, i] for i in range(5))
        T = tr.shape[0]
        s = self.s
        prof = np.clip(1.0 - s ** 2, 0.0, None)  # 1 at the mid-line, 0 at the corners
        lips = np.maximum(self.w_upper, self.w_lower)
        # jaw rotation about the x axis through the pivot (chin moves down and back)
        ang = jaw * JAW_MAX_ANGLE
        ca, sa = np.cos(ang), np.sin(ang)
        ry, rz = v[:, 1] - self.pivot[1], v[:, 2] - self.pivot[2]
        d = np.zeros((T, len(v), 3))
        d[:, :, 1] = ((ca - 1.0)[:, None] * ry[None] - sa[:, None] * rz[None]) * self.w_jaw[None]
        d[:, :, 2] = (sa[:, None] * ry[None] + (ca - 1.0)[:, None] * rz[None]) * self.w_jaw[None]
        dx_c = v[:, 0] - c[0]
        # rounding: narrower mouth, lips forward, a small funnel opening
        b_round = np.stack([
            -0.32 * dx_c * self.w_mouth,
            0.0012 * prof * (self.w_upper - self.w_lower),
            0.0055 * np.maximum(self.w_mouth * 0.6, lips) * (0.4 + 0.6 * prof),
        ], 1)
        # spreading: corners out and slightly back and up, lips thinner
        b_spread = np.stack([
            0.20 * dx_c * self.w_mouth,
            0.0008 * self.w_mouth * s ** 2 - 0.0006 * prof * (self.w_upper - self.w_lower),
            -0.0022 * self.w_mouth * np.clip(s ** 2, 0.0, 1.5),
        ], 1)
        # lower-lip tuck (f, v): the lower lip rises and is drawn in under the upper teeth
        # (plus, below, the lower arc rising to just under the upper one)
        b_tuck = np.stack([
            np.zeros(len(v)),
            0.0010 * self.w_lower * (0.3 + 0.7 * prof) + 0.0006 * self.w_upper * prof,
            -0.0035 * self.w_lower * (0.3 + 0.7 * prof),
        ], 1)
        d += (rnd[:, None, None] * b_round[None] + spread[:, None, None] * b_spread[None]
              + tuck[:, None, None] * b_tuck[None])
        # closure: both arcs move to their common mid-curve
        up, lo = self.contact_upper, self.contact_lower
        if self.mouth.has_opening and (np.any(close > 0) or np.any(tuck > 0)):
            pu = v[up][None] + d[:, up]  # (T, nu, 3)
            pl = v[lo][None] + d[:, lo]
            lo_at_up = np.einsum("ij,tjk->tik", self.interp_lower[up].toarray(), pl)
            up_at_lo = np.einsum("ij,tjk->tik", self.interp_upper[lo].toarray(), pu)
            move_u = 0.5 * (lo_at_up - pu)  # (T, nu, 3)
            move_l = 0.5 * (up_at_lo - pl)
            # f/v: the lower lip rises to 1 mm under the upper lip (vertical only, at most TUCK_MAX_RISE:
            # on meshes whose opening loop lies deep inside the mouth, e.g. FLAME, the rims are far apart)
            rise = np.zeros_like(pl)
            rise[..., 1] = np.clip(up_at_lo[..., 1] - pl[..., 1] - 0.001, 0.0, TUCK_MAX_RISE)
            wt = np.clip(tuck - close, 0.0, 1.0)  # closure already brings the lips together
            # spread the arc motion over each lip's field (only where the field is non-negligible)
            ru = np.nonzero(self.w_upper > 1e-5)[0]
            rl = np.nonzero(self.w_lower > 1e-5)[0]
            field_u = np.einsum("vj,tjk->tvk", self.interp_upper[ru].toarray(), move_u)
            il = self.interp_lower[rl].toarray()
            field_l = np.einsum("vj,tjk->tvk", il, close[:, None, None] * move_l + wt[:, None, None] * rise)
            d[:, ru] += close[:, None, None] * self.w_upper[ru][None, :, None] * field_u
            d[:, rl] += self.w_lower[rl][None, :, None] * field_l
        return d

    def animate(self, tracks: np.ndarray) -> np.ndarray:
        """(T, 5) tracks -> (T, V, 3) float32 vertex positions (rest + displacements)."""
        return (self.rest[None] + self._displace(np.asarray(tracks, dtype=np.float64))).astype(np.float32)

    def centre_pair(self) -> tuple[int, int]:
        """(upper, lower) contact vertex ids nearest the mouth's mid-line."""
        cu, cl = self.contact_upper, self.contact_lower
        xu = np.abs(self.rest[cu, 0] - self.mouth.centre[0])
        xl = np.abs(self.rest[cl, 0] - self.mouth.centre[0])
        return int(cu[np.argmin(xu)]), int(cl[np.argmin(xl)])

    def lip_gap(self, vertices: np.ndarray) -> np.ndarray:
        """(T, V, 3) -> (T,) distance (m) between the upper- and lower-lip contact vertices at the mouth centre."""
        iu, il = self.centre_pair()
        return np.linalg.norm(vertices[:, iu] - vertices[:, il], axis=-1)
