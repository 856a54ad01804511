"""DiffusionNet surface operators (mass, Laplacian, eigenbasis, tangent gradients, frames).

:func:`compute_operators` returns a :class:`SurfaceOperators` whose ``reference`` variant is
the operator set that ScanTalk's DiffusionNet is trained with (DiffusionNet's
``compute_operators``), reproduced to round-off (``../shared/parity/README.md`` section 1):

1. face normals ``n_f = c / (|c| + 1e-6)``, ``c = (v1 - v0) x (v2 - v0)`` (absolute eps);
2. vertex normals: sum of incident ``n_f``, divided by its norm;
3. tangent frames: ``e = (1,0,0)`` if ``|n . (1,0,0)| < 0.9`` else ``(0,1,0)``;
   ``X = (e - (e.n) n) / (|e - (e.n) n| + 1e-6)``, ``Y = n x X``; ``frames[i] = [X; Y; n]``;
4. cotan Laplacian (weak, PSD, un-normalised): for each face corner k opposite (i, j),
   ``w = 0.5 (e_ki . e_kj) / (|e_ki x e_kj| + 1e-10)``; ``L[i,i] += w``, ``L[j,j] += w``,
   ``L[i,j] -= w``, ``L[j,i] -= w`` (the potpourri3d ``cotan_laplacian(denom_eps=1e-10)`` matrix);
5. lumped mass: a third of each incident face's area, then ``mass += 1e-8 * mean(mass)``;
6. eigenpairs of ``(L + 1e-8 I) phi = lambda M phi``, the ``k_eig`` smallest, clipped at 0,
   ``phi^T M phi = I`` (:mod:`scantalk.geometry.eigen`);
7. gradient: per vertex i, least squares over its 1-ring (the off-diagonal entries of row i of
   L, ascending column order): ``A`` rows = ``(v_j - v_i)`` in ``(X_i, Y_i)`` coordinates,
   ``S = (A^T A + 1e-5 I)^-1 A^T R``; ``G[i,i] = -sum_j S_j``, ``G[i,j] = S_j`` with
   ``grad_x = Re G``, ``grad_y = Im G`` (``S[0]`` and ``S[1]``). Built with ``np.bincount`` on
   edge arrays (closed-form 2x2 normal equations), never a loop over vertices;
8. ``laplacian``, ``grad_x`` and ``grad_y`` are rounded through float32 (as the reference's
   float32 sparse tensors do); everything else stays float64. The unrounded matrices are what
   :func:`cotan_laplacian` and :func:`gradient_operators` return.

Units and ``eps_mode``
----------------------
The epsilons above are **absolute**, so the reference operators depend on the mesh's units
(in metres the 1e-5 ridge shrinks gradients by ~30 %, in millimetres it does nothing, and the
1e-8 identity shift is a large or a negligible eigenvalue offset). ScanTalk's checkpoints were
trained on metre-scale meshes in the VOCA frame, so:

* ``eps_mode="reference"`` (default) uses the epsilons exactly as above, in the units of the
  vertices it is given. The network must see metre-scale operators in the VOCA frame: the
  animate pipeline converts mm/cm scans to metres (``scantalk.geometry.align``) **before** it
  calls :func:`compute_operators`; this function never rescales silently.
* ``eps_mode="relative"`` is a scale- and translation-aware variant for our own models: let
  ``h`` be the mean edge length (meshes; point clouds: the mean distance to the nearest other
  point) and ``c`` the centroid, both in float64. The operators are computed with the
  reference formulas on ``p = (v - c) / h`` (so every epsilon becomes relative: face-normal and
  cotan epsilons ``1e-6 h^2`` and ``1e-10 h^2``, gradient ridge ``1e-5 h^2``, eigen shift
  ``1e-8 I`` in units where the mean edge is 1) and expressed back in the input units:
  ``mass * h^2``, ``evals / h^2``, ``evecs / h``, ``grad / h``; ``laplacian`` and ``frames``
  are dimensionless. Hence ``compute_operators(s * v + t)`` equals the scaled operators of
  ``v`` up to round-off. The mode is recorded in ``SurfaceOperators.eps_mode``.

Methods
-------
``method="cotan"`` is the reference; ``"robust"`` uses ``robust_laplacian.mesh_laplacian(v, f,
mollify_factor=1e-5)`` (intrinsic Delaunay, non-manifold tolerant; its L and mass replace steps
4-5 and its sparsity pattern defines the gradient neighbourhoods) and, for point clouds
(``faces=None``), ``robust_laplacian.point_cloud_laplacian``, PCA normals over the 30 nearest
neighbours (``scipy.spatial.cKDTree``) and the least-squares gradient over that kNN
neighbourhood (DiffusionNet's point-cloud operators). ``"auto"`` picks cotan for meshes
without non-manifold edges or degenerate faces, robust otherwise; ``SurfaceOperators.method``
and ``report["method_reason"]`` say which one was used and why.

Normals that the reference formula leaves undefined (unreferenced vertices, vertices whose face
normals cancel) are replaced by the PCA normal of their nearest neighbours (the reference uses
seeded random normals there); this never fires on clean meshes and is reported.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import scipy.sparse as sp

from scantalk.errors import MeshError, OperatorError
from scantalk.geometry.eigen import default_blas_threads, limit_blas_threads, solve_lowest_eigenpairs

__all__ = [
    "SurfaceOperators",
    "compute_operators",
    "validate_inputs",
    "face_normals",
    "vertex_normals",
    "tangent_frames",
    "cotan_laplacian",
    "vertex_mass",
    "gradient_operators",
    "round_through_float32",
    "mesh_defects",
]

Method = Literal["auto", "cotan", "robust"]
EpsMode = Literal["reference", "relative"]

#: Reference epsilons (absolute, in the mesh's units; see the module docstring).
FACE_NORMAL_EPS = 1e-6
TANGENT_EPS = 1e-6
COTAN_DENOM_EPS = 1e-10
MASS_EPS = 1e-8
EIGEN_SHIFT = 1e-8
GRAD_RIDGE = 1e-5
#: Neighbours used for point-cloud normals and gradients (DiffusionNet's value).
CLOUD_NEIGHBORS = 30
#: A face is degenerate when |c| <= DEGENERATE_RATIO * (longest edge)^2 (sliver or repeated index).
DEGENERATE_RATIO = 1e-9


@dataclass(frozen=True, eq=False)
class SurfaceOperators:
    """DiffusionNet operators of one mesh or point cloud (float64 throughout).

    Attributes:
        mass: (V,) lumped vertex areas, unit^2.
        evals: (k,) ascending Laplacian eigenvalues, 1/unit^2 (clipped at 0).
        evecs: (V, k) eigenvectors, ``evecs.T @ (mass[:, None] * evecs) = I``.
        laplacian: (V, V) CSR weak Laplacian (dimensionless), float32-rounded values.
        grad_x, grad_y: (V, V) CSR tangent-gradient operators (1/unit), float32-rounded values:
            ``grad_x @ f`` is the X-frame component of the gradient of the per-vertex field f.
        frames: (V, 3, 3) per-vertex ``[X axis, Y axis, normal]`` rows.
        method: the method actually used: ``"cotan"``, ``"robust"`` or ``"robust_cloud"``.
        eps_mode: ``"reference"`` or ``"relative"``.
        k_eig: the number of eigenpairs actually computed (after clamping).
        warnings: human-readable notes (clamped k, normal fallbacks, solver fallbacks...).
        report: JSON-serialisable details (method reason, defects, solver, timings).
    """

    mass: np.ndarray
    evals: np.ndarray
    evecs: np.ndarray
    laplacian: sp.csr_matrix
    grad_x: sp.csr_matrix
    grad_y: sp.csr_matrix
    frames: np.ndarray
    method: str
    eps_mode: str
    k_eig: int
    warnings: tuple[str, ...] = ()
    report: dict[str, Any] = field(default_factory=dict)

    @property
    def num_vertices(self) -> int:
        return int(self.mass.shape[0])


# --------------------------------------------------------------------------------------------
# input validation


def validate_inputs(vertices: Any, faces: Any, *, name: str = "<array>") -> tuple[np.ndarray, np.ndarray | None]:
    """Checked float64 (V, 3) vertices and int64 (F, 3) faces (or None for a point cloud).

    Raises:
        MeshError: wrong shapes, NaN/inf coordinates, non-integer or out-of-range face indices,
            fewer than 4 vertices, or a mesh with fewer than 2 faces.
    """
    try:
        v = np.array(vertices, dtype=np.float64, order="C", copy=True)
    except (TypeError, ValueError) as exc:
        raise MeshError(f"{name}: vertices are not numeric ({exc})") from exc
    if v.ndim != 2 or v.shape[1] != 3:
        raise MeshError(f"{name}: vertices must have shape (V, 3), got {v.shape}")
    if not np.all(np.isfinite(v)):
        bad = int(np.count_nonzero(~np.isfinite(v).all(axis=1)))
        raise MeshError(f"{name}: {bad} vertices have NaN or infinite coordinates")
    V = v.shape[0]
    if V < 4:
        raise MeshError(f"{name}: {V} vertices is too few for surface operators (need at least 4)")
    if np.all(v == v[0]):
        raise MeshError(f"{name}: all {V} vertices coincide: no surface to compute operators on")
    if faces is None:
        return v, None
    f_in = np.asarray(faces)
    if f_in.size == 0:
        return v, None
    if f_in.ndim != 2 or f_in.shape[1] != 3:
        raise MeshError(f"{name}: faces must have shape (F, 3), got {f_in.shape}")
    if not np.issubdtype(f_in.dtype, np.integer):
        if not np.issubdtype(f_in.dtype, np.floating) or not np.all(np.isfinite(f_in)) or not np.all(np.mod(f_in, 1) == 0):
            raise MeshError(f"{name}: face indices must be integers")
    f = np.array(f_in, dtype=np.int64, order="C", copy=True)
    if f.min() < 0 or f.max() >= V:
        raise MeshError(f"{name}: face indices must lie in [0, {V - 1}], found [{f.min()}, {f.max()}]")
    if f.shape[0] < 2:
        raise MeshError(f"{name}: {f.shape[0]} face(s) is too few for surface operators (need at least 2)")
    return v, f


# --------------------------------------------------------------------------------------------
# geometry pieces (all vectorised, float64)


def face_normals(vertices: np.ndarray, faces: np.ndarray, eps: float = FACE_NORMAL_EPS) -> np.ndarray:
    """(F, 3) ``c / (|c| + eps)`` with ``c = (v1 - v0) x (v2 - v0)`` (not unit length for tiny faces)."""
    c = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    return c / (np.linalg.norm(c, axis=1, keepdims=True) + eps)


def _pca_normals(points: np.ndarray, query: np.ndarray, n_neighbors: int) -> tuple[np.ndarray, np.ndarray]:
    """(Q, 3) unit PCA normals of ``query`` points and (Q, n) neighbour indices (self excluded)."""
    from scipy.spatial import cKDTree

    n = int(min(n_neighbors, points.shape[0] - 1))
    tree = cKDTree(points)
    _, idx = tree.query(points[query], k=n + 1)
    idx = np.asarray(idx).reshape(len(query), n + 1)
    # Drop the query point itself (the first hit, unless duplicates tie with it).
    self_hit = idx == query[:, None]
    keep = ~self_hit
    # Rows where the point itself is not listed (exact duplicates): drop the last column instead.
    missing = ~self_hit.any(axis=1)
    keep[missing, -1] = False
    neigh = idx[keep].reshape(len(query), n)
    rel = points[neigh] - points[query][:, None, :]
    cov = np.einsum("qni,qnj->qij", rel, rel)
    _, vecs = np.linalg.eigh(cov)
    normals = vecs[:, :, 0]
    return normals / np.linalg.norm(normals, axis=1, keepdims=True), neigh


def vertex_normals(
    vertices: np.ndarray, faces: np.ndarray, eps: float = FACE_NORMAL_EPS
) -> tuple[np.ndarray, int]:
    """(V, 3) unit vertex normals (sum of incident ``face_normals``, normalised) and the number
    of vertices that needed the PCA fallback (undefined normal: unreferenced or cancelling)."""
    fn = face_normals(vertices, faces, eps)
    V = vertices.shape[0]
    idx = faces.T.reshape(-1)  # corner 0 of every face, then corner 1, then corner 2 (np.add.at order)
    w = np.concatenate([fn, fn, fn], axis=0)
    n = np.stack([np.bincount(idx, weights=w[:, d], minlength=V) for d in range(3)], axis=1)
    norm = np.linalg.norm(n, axis=1)
    bad = ~(norm > 1e-300) | ~np.isfinite(norm)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm[:, None]
    nbad = int(bad.sum())
    if nbad:
        q = np.flatnonzero(bad)
        n[q], _ = _pca_normals(vertices, q, 16)
    return n, nbad


def tangent_frames(normals: np.ndarray, eps: float = TANGENT_EPS) -> np.ndarray:
    """(V, 3, 3) frames ``[X; Y; n]`` from unit normals (DiffusionNet's construction)."""
    V = normals.shape[0]
    cand = np.zeros((V, 3))
    use_x = np.abs(normals[:, 0]) < 0.9
    cand[use_x, 0] = 1.0
    cand[~use_x, 1] = 1.0
    b = cand - np.sum(cand * normals, axis=1, keepdims=True) * normals
    X = b / (np.linalg.norm(b, axis=1, keepdims=True) + eps)
    Y = np.cross(normals, X)
    return np.stack([X, Y, normals], axis=1)


def cotan_laplacian(vertices: np.ndarray, faces: np.ndarray, denom_eps: float = COTAN_DENOM_EPS) -> sp.csr_matrix:
    """(V, V) CSR float64 weak cotan Laplacian (PSD; module docstring, step 4), unrounded.

    Canonical CSR (sorted columns, duplicates summed, explicit zeros kept): its pattern is the
    diagonal of every referenced vertex plus both directions of every edge.
    """
    V = vertices.shape[0]
    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, kk = faces[:, (k + 1) % 3], faces[:, (k + 2) % 3], faces[:, k]
        e_ki = vertices[i] - vertices[kk]
        e_kj = vertices[j] - vertices[kk]
        w = 0.5 * np.sum(e_ki * e_kj, axis=1) / (np.linalg.norm(np.cross(e_ki, e_kj), axis=1) + denom_eps)
        rows += [i, j, i, j]
        cols += [i, j, j, i]
        vals += [w, w, -w, -w]
    L = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(V, V)).tocsr()
    L.sum_duplicates()
    L.sort_indices()
    return L


def vertex_mass(vertices: np.ndarray, faces: np.ndarray, eps: float = MASS_EPS) -> np.ndarray:
    """(V,) lumped mass: a third of every incident face's area, plus ``eps * mean``."""
    V = vertices.shape[0]
    c = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    third = np.linalg.norm(c, axis=1) / 6.0
    m = np.bincount(faces.T.reshape(-1), weights=np.concatenate([third, third, third]), minlength=V)
    return m + eps * np.mean(m)


def gradient_operators(
    vertices: np.ndarray,
    frames: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    ridge: float = GRAD_RIDGE,
) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Least-squares tangent gradients (module docstring, step 7), unrounded float64 CSR.

    Args:
        vertices: (V, 3).
        frames: (V, 3, 3) ``[X; Y; n]``.
        rows, cols: (E,) directed neighbour pairs i -> j (pairs with i == j are ignored), in the
            order the reference visits them (for meshes: L's CSR order).
        ridge: the absolute Tikhonov term added to the 2x2 normal equations (unit^2).

    Returns:
        ``(grad_x, grad_y)``, (V, V) CSR, pattern = the given pairs plus the diagonal.
    """
    V = vertices.shape[0]
    off = rows != cols
    i = np.asarray(rows[off], dtype=np.int64)
    j = np.asarray(cols[off], dtype=np.int64)
    e = vertices[j] - vertices[i]
    a = np.einsum("ij,ij->i", e, frames[i, 0, :])
    b = np.einsum("ij,ij->i", e, frames[i, 1, :])
    saa = np.bincount(i, weights=a * a, minlength=V) + ridge
    sab = np.bincount(i, weights=a * b, minlength=V)
    sbb = np.bincount(i, weights=b * b, minlength=V) + ridge
    det = saa * sbb - sab * sab
    i00, i01, i11 = sbb / det, -sab / det, saa / det
    cx = i00[i] * a + i01[i] * b
    cy = i01[i] * a + i11[i] * b
    dx = -np.bincount(i, weights=cx, minlength=V)
    dy = -np.bincount(i, weights=cy, minlength=V)
    diag = np.arange(V)
    r = np.concatenate([i, diag])
    c = np.concatenate([j, diag])
    gx = sp.coo_matrix((np.concatenate([cx, dx]), (r, c)), shape=(V, V)).tocsr()
    gy = sp.coo_matrix((np.concatenate([cy, dy]), (r, c)), shape=(V, V)).tocsr()
    for g in (gx, gy):
        g.sum_duplicates()
        g.sort_indices()
    return gx, gy


def round_through_float32(mat: sp.csr_matrix) -> sp.csr_matrix:
    """A copy of ``mat`` whose float64 values are rounded to the nearest float32 (pattern kept)."""
    out = mat.copy()
    out.data = out.data.astype(np.float32).astype(np.float64)
    return out


def mesh_defects(vertices: np.ndarray, faces: np.ndarray) -> dict[str, int]:
    """Counts of what breaks the cotan Laplacian: non-manifold edges (> 2 faces), degenerate
    faces (repeated index or ``|c| <= 1e-9 * longest_edge^2``), unreferenced vertices."""
    V = vertices.shape[0]
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.sort(e, axis=1)
    e = e[e[:, 0] != e[:, 1]]
    key = e[:, 0] * np.int64(V) + e[:, 1]
    _, counts = np.unique(key, return_counts=True)
    p0, p1, p2 = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    c = np.linalg.norm(np.cross(p1 - p0, p2 - p0), axis=1)
    lmax2 = np.max(np.stack([np.sum((p1 - p0) ** 2, 1), np.sum((p2 - p1) ** 2, 1), np.sum((p0 - p2) ** 2, 1)]), axis=0)
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])
    degenerate = repeated | (c <= DEGENERATE_RATIO * lmax2)
    referenced = np.zeros(V, dtype=bool)
    referenced[faces.reshape(-1)] = True
    return {
        "non_manifold_edges": int(np.count_nonzero(counts > 2)),
        "degenerate_faces": int(np.count_nonzero(degenerate)),
        "unreferenced_vertices": int(V - np.count_nonzero(referenced)),
    }


def _mean_edge_length(vertices: np.ndarray, faces: np.ndarray | None) -> float:
    """Mean length of the non-zero mesh edges; for point clouds the mean distance from each point
    to its nearest *distinct* neighbour (exact duplicates skipped)."""
    if faces is None:
        from scipy.spatial import cKDTree

        k = int(min(vertices.shape[0], 9))
        d, _ = cKDTree(vertices).query(vertices, k=k)
        d = np.where(d > 0, d, np.inf).min(axis=1)
        d = d[np.isfinite(d)]
        h = float(np.mean(d)) if d.size else 0.0
    else:
        e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        e = np.unique(np.sort(e, axis=1), axis=0)
        lengths = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
        lengths = lengths[lengths > 0]
        h = float(np.mean(lengths)) if lengths.size else 0.0
    if not (h > 0 and math.isfinite(h)):
        raise MeshError("all edges have zero length: no surface to compute operators on")
    return h


# --------------------------------------------------------------------------------------------
# the operators


def _potpourri_cotan(v: np.ndarray, f: np.ndarray) -> sp.csr_matrix | None:
    """potpourri3d's cotan Laplacian (the reference's own call) or None if it is unavailable/fails."""
    try:
        import potpourri3d

        L = sp.csr_matrix(potpourri3d.cotan_laplacian(v, f, denom_eps=COTAN_DENOM_EPS), dtype=np.float64)
    except Exception:  # noqa: BLE001 - any failure: use the numpy construction instead
        return None
    if L.shape != (v.shape[0], v.shape[0]):
        return None
    L.sum_duplicates()
    L.sort_indices()
    return L


def _robust_mesh(v: np.ndarray, f: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    import robust_laplacian

    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
    fk = np.ascontiguousarray(f[keep])
    if fk.shape[0] == 0:
        raise OperatorError("every face is degenerate (repeated vertex indices): no surface left")
    try:
        L, M = robust_laplacian.mesh_laplacian(np.ascontiguousarray(v), fk, mollify_factor=1e-5)
    except (RuntimeError, ValueError) as exc:
        raise OperatorError(f"robust mesh Laplacian failed: {exc}") from exc
    return sp.csr_matrix(L, dtype=np.float64), np.asarray(M.diagonal(), dtype=np.float64)


def compute_operators(
    vertices: np.ndarray,
    faces: np.ndarray | None,
    k_eig: int = 128,
    *,
    method: Method = "auto",
    eps_mode: EpsMode = "reference",
    name: str = "<array>",
) -> SurfaceOperators:
    """DiffusionNet operators of a triangle mesh (or a point cloud when ``faces`` is None).

    Args:
        vertices: (V, 3) positions (any float dtype; computed in float64), in the units the
            network expects (metres, VOCA frame, for ScanTalk checkpoints; see module docstring).
        faces: (F, 3) 0-based integer vertex indices, or None / empty for a point cloud.
        k_eig: number of Laplacian eigenpairs (clamped to V with a warning).
        method: ``"auto"``, ``"cotan"`` (the reference) or ``"robust"`` (robust-laplacian).
        eps_mode: ``"reference"`` (absolute epsilons, checkpoint-compatible) or ``"relative"``.
        name: label used in error messages (e.g. the mesh file).

    Returns:
        :class:`SurfaceOperators`.

    Raises:
        MeshError: invalid input (shapes, NaN/inf, face indices out of range, too small).
        OperatorError: the operators cannot be computed (non-finite Laplacian/mass, eigen-solve
            failure).

    BLAS runs single-threaded inside (``SCANTALK_BLAS_THREADS`` overrides; see
    :func:`scantalk.geometry.eigen.limit_blas_threads`).
    """
    with limit_blas_threads(default_blas_threads()):
        return _compute_operators(vertices, faces, k_eig, method=method, eps_mode=eps_mode, name=name)


def _compute_operators(
    vertices: np.ndarray,
    faces: np.ndarray | None,
    k_eig: int,
    *,
    method: str,
    eps_mode: str,
    name: str,
) -> SurfaceOperators:
    t_start = time.perf_counter()
    if method not in ("auto", "cotan", "robust"):
        raise OperatorError(f"unknown method {method!r}: use 'auto', 'cotan' or 'robust'")
    if eps_mode not in ("reference", "relative"):
        raise OperatorError(f"unknown eps_mode {eps_mode!r}: use 'reference' or 'relative'")
    if int(k_eig) < 1:
        raise OperatorError(f"k_eig must be >= 1, got {k_eig}")
    v_in, f = validate_inputs(vertices, faces, name=name)
    warnings_: list[str] = []
    timings: dict[str, float] = {}
    report: dict[str, Any] = {"eps_mode": eps_mode, "method_requested": method}

    if eps_mode == "relative":
        scale = _mean_edge_length(v_in, f)
        center = v_in.mean(axis=0)
        v = (v_in - center) / scale
        report.update(scale=scale, center=center.tolist())
    else:
        scale = 1.0
        v = v_in  # the epsilons act in the input's own units
    V = v.shape[0]

    # ---- choose the method
    t = time.perf_counter()
    if f is None:
        used = "robust_cloud"
        report["method_reason"] = "no faces: point cloud"
    else:
        defects = mesh_defects(v, f)
        report["defects"] = defects
        if defects["unreferenced_vertices"]:
            warnings_.append(
                f"{defects['unreferenced_vertices']} unreferenced vertices (isolated in the operators; repair the mesh)"
            )
        if method == "auto":
            broken = defects["non_manifold_edges"] > 0 or defects["degenerate_faces"] > 0
            used = "robust" if broken else "cotan"
            report["method_reason"] = (
                f"{defects['non_manifold_edges']} non-manifold edges, {defects['degenerate_faces']} degenerate faces"
                if broken
                else "clean manifold mesh"
            )
        else:
            used = method
            report["method_reason"] = "requested"
    timings["inspect"] = time.perf_counter() - t

    # ---- Laplacian and mass
    t = time.perf_counter()
    if used == "cotan":
        L = None
        if defects["non_manifold_edges"] == 0 and defects["degenerate_faces"] == 0:
            L = _potpourri_cotan(v, f)  # bit-identical to the reference where it applies
        if L is None:
            L = cotan_laplacian(v, f)
        mass = vertex_mass(v, f)
        if not (np.all(np.isfinite(L.data)) and np.all(np.isfinite(mass)) and np.all(mass > 0)):
            if method == "cotan":
                raise OperatorError(f"{name}: the cotan Laplacian or mass is not finite/positive; use method='robust'")
            used = "robust"
            report["method_reason"] = "cotan Laplacian or mass not finite/positive"
    if used == "robust":
        L, mass = _robust_mesh(v, f)
        mass = mass + MASS_EPS * np.mean(mass)
    cloud_neigh = None
    if used == "robust_cloud":
        import robust_laplacian

        n_nb = int(min(CLOUD_NEIGHBORS, V - 1))
        try:
            L, M = robust_laplacian.point_cloud_laplacian(
                np.ascontiguousarray(v), mollify_factor=1e-5, n_neighbors=n_nb
            )
        except (RuntimeError, ValueError) as exc:
            raise OperatorError(
                f"{name}: point-cloud Laplacian failed ({exc}); the points may be collinear or coincident"
            ) from exc
        L = sp.csr_matrix(L, dtype=np.float64)
        mass = np.asarray(M.diagonal(), dtype=np.float64)
        mass = mass + MASS_EPS * np.mean(mass)
    L.sum_duplicates()
    L.sort_indices()
    if not (np.all(np.isfinite(L.data)) and np.all(np.isfinite(mass)) and np.all(mass > 0)):
        raise OperatorError(f"{name}: the {used} Laplacian or mass has non-finite or non-positive values")
    timings["laplacian"] = time.perf_counter() - t

    # ---- frames
    t = time.perf_counter()
    if used == "robust_cloud":
        normals, cloud_neigh = _pca_normals(v, np.arange(V), CLOUD_NEIGHBORS)
    else:
        normals, nbad = vertex_normals(v, f)
        if nbad:
            warnings_.append(f"{nbad} vertices have no defined normal; used the PCA normal of their neighbours")
    frames = tangent_frames(normals)
    if not np.all(np.isfinite(frames)):
        raise OperatorError(f"{name}: non-finite tangent frames (degenerate geometry)")
    timings["frames"] = time.perf_counter() - t

    # ---- gradients
    t = time.perf_counter()
    if cloud_neigh is not None:
        rows = np.repeat(np.arange(V), cloud_neigh.shape[1])
        cols = cloud_neigh.reshape(-1)
    else:
        coo = L.tocoo()
        rows, cols = coo.row.astype(np.int64), coo.col.astype(np.int64)
    gx, gy = gradient_operators(v, frames, rows, cols)
    if not (np.all(np.isfinite(gx.data)) and np.all(np.isfinite(gy.data))):
        raise OperatorError(f"{name}: non-finite gradient operator")
    timings["gradient"] = time.perf_counter() - t

    # ---- eigenbasis
    t = time.perf_counter()
    A = (L + EIGEN_SHIFT * sp.identity(V, format="csr")).tocsc()
    eig = solve_lowest_eigenpairs(A, mass, int(k_eig), points=v)
    warnings_ += eig.report.pop("warnings", [])
    report["eigen"] = eig.report
    timings["eigen"] = time.perf_counter() - t
    evals, evecs = eig.evals, eig.evecs

    if eps_mode == "relative":
        mass = mass * scale**2
        evals = evals / scale**2
        evecs = evecs / scale
        gx = gx * (1.0 / scale)
        gy = gy * (1.0 / scale)

    timings["total"] = time.perf_counter() - t_start
    report["timings_s"] = timings
    report["warnings"] = list(warnings_)
    return SurfaceOperators(
        mass=mass,
        evals=evals,
        evecs=evecs,
        laplacian=round_through_float32(L),
        grad_x=round_through_float32(sp.csr_matrix(gx)),
        grad_y=round_through_float32(sp.csr_matrix(gy)),
        frames=frames,
        method=used,
        eps_mode=eps_mode,
        k_eig=int(evals.shape[0]),
        warnings=tuple(warnings_),
        report=report,
    )
