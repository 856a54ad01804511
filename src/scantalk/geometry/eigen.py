"""The low end of the spectrum of ``A phi = lambda M phi`` (A sparse symmetric PSD, M diagonal > 0).

This is the eigen-solve behind :func:`scantalk.geometry.operators.compute_operators`. It
returns the ``k`` smallest eigenpairs, ``phi^T M phi = I``, ascending eigenvalues clipped at 0,
and never hangs or returns NaN: every solver below has a hard bound on its work, and a
failure that the fallbacks cannot fix raises :class:`~scantalk.errors.OperatorError`.

Solvers, in the order they are tried (``report["solver"]`` says which one answered):

1. ``"dense"`` when ``V <= DENSE_MAX_VERTICES`` (or ``k`` is within ``V / 3`` of ``V``): the
   dense shift-inverted problem ``W = M^1/2 (A - sigma M)^-1 M^1/2`` with LAPACK ``eigh``
   (exact up to round-off; Lanczos is already 2x faster at 845 vertices, measured). Only for
   small V, so no large dense matrix is ever built.
2. ``"lanczos"``: shift-invert Lanczos with full re-orthogonalisation on the same ``W``,
   written here because for k = 128 it needs the same ~2.5 k solves as ARPACK without
   ARPACK's implicit-restart overhead (about 2x faster on 5k-vertex meshes). ``A - sigma M``
   is factored once by SuperLU (symmetric mode, minimum-degree ordering; SPD since
   ``sigma < 0``). The Krylov dimension is bounded (``max_dim``); convergence is declared when
   every wanted Ritz pair has ``|residual| <= tol * theta``.
3. ``"arpack"``: ``scipy.sparse.linalg.eigsh`` in shift-invert mode with the same factor as
   ``OPinv`` and a bounded ``maxiter``, when Lanczos did not converge.
4. ``"dense"`` again (up to ``DENSE_FALLBACK_MAX_VERTICES``) when both iterative solvers failed.

Problems whose matrix has several connected components (FLAME's eyeballs, scan debris,
isolated vertices) are solved per component (:func:`_solve_components`): the largest one for
k pairs, the others only below its k-th eigenvalue; ``report["solver"]`` then reads e.g.
``"lanczos+components"``. Above ``ND_MIN_VERTICES`` vertices the factor uses a geometric
nested-dissection ordering (:func:`nested_dissection_order`) instead of SuperLU's minimum
degree (same fill on surfaces, 5x cheaper to compute at 134k vertices).

``sigma`` (default ``-0.05 * lambda_weyl``, with ``lambda_weyl = 4 pi k / sum(M)`` Weyl's
estimate of the k-th eigenvalue) is negative so that ``A - sigma M`` is SPD for any PSD ``A``;
it only changes the speed and conditioning of the solve, not the problem (at this value the
spectrum of W spans only ~20x, so Lanczos keeps its orthogonality cheaply). When
the factorisation fails, ``sigma`` is retried 10x and 100x further from 0. Eigenvalues are
returned as ``sigma + 1/theta``; the eigenvalues below ``0.03 lambda_weyl`` (which lose digits
there) are re-computed by a Rayleigh-Ritz step in the cancellation-free edge form.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
import warnings as _warnings
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from scantalk.errors import OperatorError

__all__ = ["EigenResult", "DENSE_MAX_VERTICES", "solve_lowest_eigenpairs", "limit_blas_threads"]

#: Meshes up to this many vertices are solved densely (LAPACK beats Krylov methods there).
DENSE_MAX_VERTICES = 500
#: Largest V for the last-resort dense fallback (a V x V float64 matrix: 8000 -> 512 MB).
DENSE_FALLBACK_MAX_VERTICES = 6000


_SET_NAMES = ("openblas_set_num_threads", "scipy_openblas_set_num_threads", "scipy_openblas_set_num_threads64_",
              "openblas_set_num_threads64_", "MKL_Set_Num_Threads")
_GET_NAMES = ("openblas_get_num_threads", "scipy_openblas_get_num_threads", "scipy_openblas_get_num_threads64_",
              "openblas_get_num_threads64_", "MKL_Get_Max_Threads")


def _blas_handles() -> list[tuple[Callable[[int], Any], Callable[[], int]]]:
    """(set, get) thread-count functions of every OpenBLAS/MKL library loaded in this process."""
    import ctypes

    paths: set[str] = set()
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                p = line.rsplit(None, 1)[-1]
                low = p.rsplit("/", 1)[-1].lower()
                if (".so" in low) and ("openblas" in low or "mkl_rt" in low):
                    paths.add(p)
    except OSError:
        return []
    handles = []
    for p in sorted(paths):
        try:
            lib = ctypes.CDLL(p)
        except OSError:
            continue
        setter = next((getattr(lib, n) for n in _SET_NAMES if hasattr(lib, n)), None)
        getter = next((getattr(lib, n) for n in _GET_NAMES if hasattr(lib, n)), None)
        if setter is not None and getter is not None:
            getter.restype = ctypes.c_int
            handles.append((setter, getter))
    return handles


@contextlib.contextmanager
def limit_blas_threads(n: int | None = 1) -> Iterator[None]:
    """Run the body with at most ``n`` BLAS threads (None: leave as is), restoring them after.

    The operator precompute does many small dense products; with several OpenBLAS threads on a
    busy machine they get 10x slower (measured here: 0.6 s vs 7-23 s for FLAME_sample), so it runs
    single-threaded by default (``SCANTALK_BLAS_THREADS`` overrides). Uses threadpoolctl when it
    is installed, else the OpenBLAS/MKL entry points of the libraries already loaded.
    """
    if n is None:
        yield
        return
    try:
        from threadpoolctl import threadpool_limits  # type: ignore[import-not-found]
    except ImportError:
        threadpool_limits = None
    if threadpool_limits is not None:
        with threadpool_limits(limits=int(n), user_api="blas"):
            yield
        return
    handles = _blas_handles()
    saved = []
    for setter, getter in handles:
        try:
            saved.append((setter, int(getter())))
            setter(int(n))
        except Exception:  # noqa: BLE001 - a library we cannot drive is left alone
            continue
    try:
        yield
    finally:
        for setter, old in saved:
            try:
                setter(old)
            except Exception:  # noqa: BLE001
                pass


def default_blas_threads() -> int | None:
    """``$SCANTALK_BLAS_THREADS`` (an int, or "none" to leave BLAS alone); default 1."""
    env = os.environ.get("SCANTALK_BLAS_THREADS", "").strip().lower()
    if env in ("none", "off", "0"):
        return None
    try:
        return max(1, int(env)) if env else 1
    except ValueError:
        return 1


class _Skip(Exception):
    """A solver that the caller excluded."""


@dataclass
class EigenResult:
    """Eigenpairs of ``A phi = lambda M phi``.

    Attributes:
        evals: (k,) float64, ascending, clipped at 0 (units: those of A / M).
        evecs: (V, k) float64, M-orthonormal columns.
        report: JSON-serialisable facts (solver, sigma, Krylov dimension, residuals, warnings).
    """

    evals: np.ndarray
    evecs: np.ndarray
    report: dict[str, Any] = field(default_factory=dict)


#: Above this many vertices (and when positions are given) the factor uses a geometric
#: nested-dissection ordering instead of SuperLU's minimum degree: same fill on surface
#: meshes, but the ordering costs 0.6 s instead of ~6 s at 134k vertices (measured).
ND_MIN_VERTICES = 30_000


def nested_dissection_order(K: sp.spmatrix, points: np.ndarray, leaf: int = 64) -> np.ndarray:
    """A fill-reducing permutation of the symmetric sparsity graph of ``K`` (V x V) from the
    vertex positions ``points`` (V, 3): recursive median bisection along the longest bounding
    box axis; the vertices of one half that touch the other half form the separator, numbered
    after both halves. Returns (V,) int64, a permutation of ``arange(V)``.
    """
    n = K.shape[0]
    A = sp.csr_matrix(K, copy=True)
    A.setdiag(0)
    A.eliminate_zeros()
    label = np.zeros(n, dtype=np.int8)
    pieces: list[np.ndarray] = []
    # explicit stack of (indices, is_separator); pieces are emitted in post-order
    stack: list[tuple[np.ndarray, bool]] = [(np.arange(n), False)]
    while stack:
        idx, emit = stack.pop()
        if emit or idx.shape[0] <= leaf:
            pieces.append(idx)
            continue
        c = points[idx]
        ax = int(np.argmax(c.max(axis=0) - c.min(axis=0)))
        x = c[:, ax]
        med = np.median(x)
        left, right = idx[x < med], idx[x >= med]
        if left.shape[0] == 0 or right.shape[0] == 0:
            pieces.append(idx)
            continue
        label[right] = 2
        sub = A[left]
        touches = np.zeros(left.shape[0], dtype=bool)
        if sub.nnz:
            hit = (label[sub.indices] == 2).astype(np.int64)
            starts = sub.indptr[:-1]
            nonempty = np.diff(sub.indptr) > 0
            counts = np.zeros(left.shape[0], dtype=np.int64)
            counts[nonempty] = np.add.reduceat(hit, starts[nonempty])
            touches = counts > 0
        label[right] = 0
        # post-order: left part, right part, then the separator (pushed in reverse)
        stack.append((left[touches], True))
        stack.append((right, False))
        stack.append((left[~touches], False))
    order = np.concatenate(pieces)
    return order


def _factor(K: sp.csc_matrix, points: np.ndarray | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """A solver for ``K x = b`` (K sparse SPD; b (V,) or (V, r)), via SuperLU in symmetric mode."""
    n = K.shape[0]
    perm = None
    if points is not None and n >= ND_MIN_VERTICES:
        perm = nested_dissection_order(K, points)
        K = sp.csc_matrix(K[perm][:, perm])
    with _warnings.catch_warnings():
        _warnings.simplefilter("error", sla.MatrixRankWarning)
        lu = sla.splu(
            K,
            permc_spec="MMD_AT_PLUS_A" if perm is None else "NATURAL",
            diag_pivot_thresh=0.0,
            options={"SymmetricMode": True},
        )
    if perm is None:
        return lu.solve
    inv = np.empty_like(perm)
    inv[perm] = np.arange(n)

    def solve(b: np.ndarray) -> np.ndarray:
        return lu.solve(np.asfortranarray(b[perm]))[inv]

    return solve


def _chol_qr2(Z: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    """CholeskyQR2 of the rows of Z (b, n): two passes of ``G = Z Z^T = C C^T``, ``Q = C^-1 Z``.
    Two small GEMMs instead of a Householder QR of an (n, b) matrix (~10x faster at 134k
    vertices). Returns ``(Q, R)`` with ``Z = R^T Q``, R upper triangular, or ``(None, _)`` when
    the block is (nearly) rank deficient, where the caller falls back to Householder QR."""
    b = Z.shape[0]
    R_total = np.eye(b)
    Q = Z
    for _ in range(2):
        G = Q @ Q.T
        d = np.sqrt(np.clip(np.diag(G), 0, None))
        if not np.all(np.isfinite(G)) or d.min() <= 1e-6 * max(float(d.max()), 1e-300):
            return None, R_total
        try:
            C = np.linalg.cholesky(G)
        except np.linalg.LinAlgError:
            return None, R_total
        Q = np.linalg.solve(C, Q)
        R_total = C.T @ R_total
    return np.ascontiguousarray(Q), R_total


def _orthonormal_block(
    Z: np.ndarray, Q: np.ndarray, rng: np.random.Generator, scale: float
) -> tuple[np.ndarray, np.ndarray]:
    """``Z = Rc^T @ Qn`` with orthonormal rows ``Qn`` (b, n) and upper-triangular ``Rc`` (b, b).

    Rank-deficient directions (an invariant subspace was reached) are replaced by random rows
    orthogonal to the basis ``Q`` and to the block, with the matching row of ``Rc`` zeroed.
    """
    Qn, Rc = _chol_qr2(Z) if Z.shape[0] * Z.shape[1] >= 200_000 else (None, None)
    if Qn is None:
        Qc, Rc = np.linalg.qr(Z.T)
        Qn = np.ascontiguousarray(Qc.T)
    weak = np.abs(np.diag(Rc)) <= 1e-12 * max(scale, 1e-300)
    for i in np.flatnonzero(weak):
        nz = 0.0
        for _ in range(5):
            z = rng.standard_normal(Z.shape[1])
            others = np.delete(Qn, i, axis=0)
            for _ in range(2):
                if Q.shape[0]:
                    z -= (Q @ z) @ Q
                z -= (others @ z) @ others
            nz = float(np.linalg.norm(z))
            if nz > 1e-8:
                break
        if nz <= 1e-8:
            raise OperatorError("eigen-solve: Krylov basis exhausted (the mesh has fewer modes than requested)")
        Qn[i] = z / nz
        Rc[i, :] = 0.0
    return Qn, Rc


#: Lanczos re-orthogonalisation threshold: overlaps below this (relative) are left alone.
REORTH_TOL = 1e-13


def _lanczos(
    apply_w: Callable[[np.ndarray], np.ndarray],
    n: int,
    k: int,
    *,
    tol: float,
    max_dim: int,
    rng: np.random.Generator,
    block: int = 2,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """k largest eigenpairs of the symmetric PSD operator ``apply_w`` (n x n).

    Block Lanczos (block size ``block``: the factor is applied to ``block`` vectors at once and
    the re-orthogonalisation reads the basis once per block) with full re-orthogonalisation
    (classical Gram-Schmidt plus a DGKS second pass when the first one cancelled a lot), Krylov
    dimension at most ``max_dim``. ``apply_w`` maps (n, b) to (n, b). Returns ``(theta (k,)
    descending, Y (n, k) orthonormal columns, residual norms (k,), dimension used)``; the
    caller judges convergence from the residuals.

    Recurrence (rows are basis vectors): ``Q_j W = B_{j-1} Q_{j-1} + A_j Q_j + B_j^T Q_{j+1}``;
    the projected matrix is block tridiagonal with ``A_j`` on the diagonal and ``B_j`` below it.
    """
    b = int(block)
    max_dim = max(b, (max_dim // b) * b)
    Q = np.empty((max_dim + b, n))
    T = np.zeros((max_dim, max_dim))
    Q[:b], _ = _orthonormal_block(rng.standard_normal((b, n)), Q[:0], rng, 1.0)
    next_check = min(max_dim, max(k + 2 * b, int((2.3 + 0.14 * b) * k)))  # measured: ~(2.4 + 0.15 b) k
    check_step = max(2 * b, k // 16)
    scale = 0.0
    history: list[tuple[int, float]] = []
    B_prev = np.zeros((b, b))
    m = 0
    while True:
        s = m
        Qj = Q[s : s + b]
        Z = np.ascontiguousarray(apply_w(Qj.T).T)
        if not np.all(np.isfinite(Z)):
            raise OperatorError("eigen-solve: the factorised operator produced non-finite values")
        Aj = Z @ Qj.T
        Aj = 0.5 * (Aj + Aj.T)
        Z -= Aj @ Qj
        if s > 0:
            Z -= B_prev @ Q[s - b : s]
        basis = Q[: s + b]
        # Full re-orthogonalisation, measured: the overlaps C with the whole basis are always
        # computed, but subtracted only when one exceeds REORTH_TOL (relative to its row); with
        # the default shift they stay ~1e-15 (the spectrum of W is compressed), so the second
        # pass over the basis is mostly skipped. DGKS second pass when a subtraction cancelled a lot.
        norm0 = np.linalg.norm(Z, axis=1)
        C = Z @ basis.T
        if np.any(np.abs(C) > REORTH_TOL * norm0[:, None]):
            Z -= C @ basis
            if np.linalg.norm(Z) < 0.7071 * np.linalg.norm(norm0):
                Z -= (Z @ basis.T) @ basis
        T[s : s + b, s : s + b] = Aj
        scale = max(scale, float(np.abs(Aj).max()))
        m = s + b
        Qn, Bj = _orthonormal_block(Z, basis, rng, scale)
        if m < max_dim:
            T[m : m + b, s:m] = Bj
            T[s:m, m : m + b] = Bj.T
        Q[m : m + b] = Qn
        B_prev = Bj
        if m >= max_dim or (m >= next_check and m >= k):
            theta, S = la.eigh(T[:m, :m], driver="evd")
            kk = min(k, m)
            theta = theta[::-1][:kk].copy()
            S = np.ascontiguousarray(S[:, ::-1][:, :kk])
            res = np.linalg.norm(Bj @ S[m - b : m, :], axis=0)
            worst = float(np.max(res / np.maximum(np.abs(theta), 1e-300)))
            if m >= max_dim or worst <= tol:
                return theta, Q[:m].T @ S, res, m
            # Next check: extrapolate the (log-linear) decay of the worst relative residual
            # from the last two checks; at least 2 blocks, at most k/4 further.
            step = check_step
            if history and worst < history[-1][1]:
                m0, w0 = history[-1]
                rate = (math.log(worst) - math.log(w0)) / (m - m0)
                step = int(math.ceil(math.log(tol / worst) / rate)) if rate < 0 else check_step
            history.append((m, worst))
            step = min(max(step, 2 * b), max(2 * b, k // 4))
            next_check = min(max_dim, m + step)


#: Default shift: ``sigma = -SIGMA_FRACTION * 4 pi k / area`` (a fraction of the k-th eigenvalue).
#: 0.05 keeps the spectrum of W within ~20x, so Lanczos loses orthogonality slowly; the digits
#: that ``sigma + 1/theta`` loses on the near-zero eigenvalues are restored by _refine_small.
SIGMA_FRACTION = 0.05


def _refine_limit(sigma: float, lam_weyl: float) -> float:
    """Eigenvalues below this lose more than ~1.5 digits in ``sigma + 1/theta``: refine them."""
    return min(100.0 * abs(sigma), 0.03 * lam_weyl)


def _refine_small(A: sp.spmatrix, mass: np.ndarray, evals: np.ndarray, evecs: np.ndarray, limit: float) -> int:
    """Rayleigh-Ritz refinement, in place, of the eigenpairs with ``evals < limit``.

    ``sigma + 1/theta`` loses ``|sigma| / lambda`` digits for eigenvalues near 0 (the null space
    of each connected component). Their Rayleigh quotients are recomputed with the edge form
    ``phi^T A phi = sum_i r_i phi_i^2 + sum_{i<j} (-A_ij) (phi_i - phi_j)^2`` (``r = A 1``), which
    has no cancellation for smooth vectors, then the small block is re-diagonalised.
    """
    sel = np.flatnonzero(evals < limit)
    if sel.size == 0:
        return 0
    P = evecs[:, sel]
    up = sp.triu(A, k=1, format="coo")
    r = np.asarray(A.sum(axis=1)).ravel()
    D = P[up.row] - P[up.col]
    G = (D.T * (-up.data)) @ D + (P.T * r) @ P
    B = (P.T * mass) @ P
    G = 0.5 * (G + G.T)
    B = 0.5 * (B + B.T)
    lam, U = la.eigh(G, B)
    evals[sel] = lam
    evecs[:, sel] = P @ U
    return int(sel.size)


def _finish(
    evals: np.ndarray, evecs: np.ndarray, report: dict[str, Any]
) -> EigenResult:
    order = np.argsort(evals, kind="stable")
    evals = np.clip(evals[order], 0.0, None)
    evecs = np.ascontiguousarray(evecs[:, order])
    if not (np.all(np.isfinite(evals)) and np.all(np.isfinite(evecs))):
        raise OperatorError(f"eigen-solve ({report.get('solver')}) produced non-finite values")
    return EigenResult(evals, evecs, report)


def _dense(A: sp.spmatrix, mass: np.ndarray, k: int, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Dense shift-invert: eigenpairs of W = M^1/2 (A - sigma M)^-1 M^1/2 (small V only)."""
    sq = np.sqrt(mass)
    K = A.toarray() - sigma * np.diag(mass)
    c = la.cho_factor(K, lower=True, check_finite=True)
    W = sq[:, None] * la.cho_solve(c, np.diag(sq))
    W = 0.5 * (W + W.T)
    n = W.shape[0]
    theta, Y = la.eigh(W, subset_by_index=[n - k, n - 1], driver="evr")
    if np.any(theta <= 0.0):
        raise OperatorError("dense eigen-solve: the shifted operator is not positive definite")
    return sigma + 1.0 / theta, Y / sq[:, None]


def solve_lowest_eigenpairs(
    A: sp.spmatrix,
    mass: np.ndarray,
    k: int,
    *,
    sigma: float | None = None,
    tol: float = 1e-10,
    seed: int = 0,
    dense_max_vertices: int = DENSE_MAX_VERTICES,
    block: int | None = None,
    solvers: tuple[str, ...] = ("lanczos", "arpack", "dense"),
    points: np.ndarray | None = None,
) -> EigenResult:
    """The ``k`` smallest eigenpairs of ``A phi = lambda diag(mass) phi``.

    Args:
        A: (V, V) sparse symmetric positive semi-definite matrix (e.g. L + 1e-8 I).
        mass: (V,) float64, all > 0.
        k: number of eigenpairs; clamped to V (dense) with a warning in the report.
        sigma: shift (< 0); default ``-0.05 * 4 pi k / sum(mass)``.
        tol: Lanczos convergence, ``|residual_i| <= tol * theta_i``.
        seed: seed of the Lanczos start vector (results are deterministic for a given seed).
        dense_max_vertices: V up to which the dense solver is used directly.
        block: Lanczos block size; default 4 up to 40k vertices, 8 above (larger blocks read
            the Krylov basis less often and solve several right-hand sides per pass; measured
            fastest on 5k-134k vertex meshes).
        solvers: the iterative solvers to try, in order, and whether the dense fallback is
            allowed (``"dense"``); for tests and diagnostics.
        points: (V, 3) vertex positions; when given, large problems are factored with the
            geometric :func:`nested_dissection_order` (much faster than minimum degree).

    Returns:
        :class:`EigenResult` (evals ascending, clipped at 0; evecs M-orthonormal).

    Raises:
        OperatorError: non-finite input, or no solver produced a finite, converged result.

    Runs with BLAS limited to ``SCANTALK_BLAS_THREADS`` (default 1) threads.
    """
    with limit_blas_threads(default_blas_threads()):
        return _solve(A, mass, k, sigma=sigma, tol=tol, seed=seed, dense_max_vertices=dense_max_vertices,
                      block=block, solvers=solvers, points=points)


def _solve(
    A: sp.spmatrix,
    mass: np.ndarray,
    k: int,
    *,
    sigma: float | None,
    tol: float,
    seed: int,
    dense_max_vertices: int,
    block: int | None,
    solvers: tuple[str, ...],
    points: np.ndarray | None,
) -> EigenResult:
    """Split into connected components (A is block diagonal there) when that pays off."""
    from scipy.sparse.csgraph import connected_components

    V = int(A.shape[0])
    kw = dict(sigma=sigma, tol=tol, seed=seed, dense_max_vertices=dense_max_vertices, block=block,
              solvers=solvers)
    if V <= dense_max_vertices or sigma is not None or int(k) < 1:
        return _solve_connected(A, mass, k, points=points, **kw)
    A = sp.csr_matrix(A, dtype=np.float64)
    ncomp, labels = connected_components(A, directed=False)
    if ncomp == 1:
        return _solve_connected(A, mass, k, points=points, **kw)
    return _solve_components(A, mass, int(k), ncomp, labels, points=points, **kw)


def _solve_components(
    A: sp.csr_matrix,
    mass: np.ndarray,
    k: int,
    ncomp: int,
    labels: np.ndarray,
    *,
    points: np.ndarray | None,
    **kw: Any,
) -> EigenResult:
    """The k smallest eigenpairs of a block-diagonal problem, one connected component at a time.

    The largest component is solved for k pairs; its k-th eigenvalue is the cut. Every other
    component is solved for the pairs below the cut (a Weyl estimate of their number, doubled
    until the cut is passed), so eyeballs and debris islands cost a few dense/Lanczos solves on
    their own vertices instead of widening the Krylov space of the whole mesh. The union,
    sorted, is cut to k (eigenvectors are zero outside their component).
    """
    t0 = time.perf_counter()
    V = A.shape[0]
    mass = np.asarray(mass, dtype=np.float64)
    warnings_: list[str] = []
    if k > V:
        warnings_.append(f"k_eig={k} > V={V}: clamped to {V}")
        k = V
    sizes = np.bincount(labels, minlength=ncomp)
    by_label = np.argsort(labels, kind="stable")
    starts = np.concatenate([[0], np.cumsum(sizes)])
    comps = sorted(range(ncomp), key=lambda c: -sizes[c])
    parts: list[tuple[np.ndarray, EigenResult]] = []
    cut = math.inf
    summary = []
    for rank, c in enumerate(comps):
        idx = by_label[starts[c] : starts[c + 1]]
        n_c = idx.shape[0]
        m_c = mass[idx]
        if n_c == 1:  # an isolated vertex: lambda = A_ii / m_i, phi = e_i / sqrt(m_i)
            a_ii = float(A[idx[0], idx[0]])
            r = EigenResult(np.array([max(a_ii, 0.0) / m_c[0]]), np.array([[1.0 / math.sqrt(m_c[0])]]),
                            {"solver": "isolated", "warnings": []})
            parts.append((idx, r))
            summary.append({"vertices": 1, "k": 1, "solver": "isolated"})
            continue
        A_c = A[idx][:, idx]
        p_c = None if points is None else points[idx]
        limit = min(n_c, k)
        if rank == 0 or not math.isfinite(cut):
            kc = limit
        else:
            est = cut * float(m_c.sum()) / (4.0 * math.pi)
            kc = min(limit, int(1.5 * est) + 8)
        while True:
            r = _solve_connected(A_c, m_c, kc, points=p_c, **kw)
            if kc >= limit or r.evals[-1] >= cut:
                break
            kc = min(limit, 2 * kc)
        if rank == 0 and kc == k:
            cut = float(r.evals[-1])
        parts.append((idx, r))
        warnings_ += r.report.get("warnings", [])
        summary.append({"vertices": int(n_c), "k": int(r.evals.shape[0]), "solver": r.report.get("solver")})
    evals = np.concatenate([r.evals for _, r in parts])
    owner = np.concatenate([np.full(r.evals.shape[0], i) for i, (_, r) in enumerate(parts)])
    column = np.concatenate([np.arange(r.evals.shape[0]) for _, r in parts])
    keep = np.argsort(evals, kind="stable")[:k]
    evecs = np.zeros((V, keep.shape[0]))
    for out_col, j in enumerate(keep):
        idx, r = parts[owner[j]]
        evecs[idx, out_col] = r.evecs[:, column[j]]
    main = parts[0][1].report
    report: dict[str, Any] = {
        "k_requested": int(k),
        "k": int(keep.shape[0]),
        "warnings": warnings_,
        "solver": f"{main.get('solver')}+components",
        "components": int(ncomp),
        "component_solves": summary[:20],
        "sigma": main.get("sigma"),
        "krylov_dim": main.get("krylov_dim"),
        "max_rel_residual": main.get("max_rel_residual"),
        "seconds": time.perf_counter() - t0,
    }
    return _finish(evals[keep], evecs, report)


def _solve_connected(
    A: sp.spmatrix,
    mass: np.ndarray,
    k: int,
    *,
    sigma: float | None,
    tol: float,
    seed: int,
    dense_max_vertices: int,
    block: int | None,
    solvers: tuple[str, ...],
    points: np.ndarray | None,
) -> EigenResult:
    t0 = time.perf_counter()
    V = int(A.shape[0])
    mass = np.asarray(mass, dtype=np.float64)
    warnings_: list[str] = []
    if mass.shape != (V,) or not np.all(np.isfinite(mass)) or np.any(mass <= 0):
        raise OperatorError("eigen-solve: the mass vector must be finite and positive for every vertex")
    A = sp.csc_matrix(A, dtype=np.float64)
    if not np.all(np.isfinite(A.data)):
        raise OperatorError("eigen-solve: the Laplacian has non-finite entries")
    k_req = int(k)
    if k_req < 1:
        raise OperatorError(f"eigen-solve: k_eig must be >= 1, got {k_req}")
    if k_req > V:
        warnings_.append(f"k_eig={k_req} > V={V}: clamped to {V} (all eigenpairs, dense solver)")
        k = V
    lam_weyl = 4.0 * math.pi * k / float(mass.sum())
    if sigma is None:
        sigma = -SIGMA_FRACTION * lam_weyl
    if not (math.isfinite(sigma) and sigma < 0):
        raise OperatorError(f"eigen-solve: sigma must be finite and negative, got {sigma}")
    report: dict[str, Any] = {"k_requested": k_req, "k": int(k), "warnings": warnings_}

    use_dense = V <= dense_max_vertices or k > V - max(8, V // 3)
    if use_dense and V > DENSE_FALLBACK_MAX_VERTICES:
        if k >= V:
            k = V - 1
            report["k"] = k
            warnings_.append(f"k_eig clamped to V-1={k} (mesh too large for the dense solver)")
        use_dense = False
    if use_dense:
        evals, evecs = _dense_with_retries(A, mass, k, sigma, report)
        report.update(solver="dense", seconds=time.perf_counter() - t0)
        return _finish(evals, evecs, report)

    sq = np.sqrt(mass)
    M = sp.diags(mass, format="csc")
    solve = None
    for attempt in range(3):
        s = sigma * (10.0 ** attempt)
        try:
            solve = _factor((A - s * M).tocsc(), points)
            sigma = s
            break
        except (RuntimeError, sla.MatrixRankWarning) as exc:  # singular factor
            warnings_.append(f"factorisation with sigma={s:.3g} failed ({exc}); retrying further from 0")
    if solve is None:
        raise OperatorError("eigen-solve: could not factorise L - sigma M for any shift (is the mesh degenerate?)")
    report["sigma"] = float(sigma)

    sq2 = sq[:, None]

    def apply_w(x: np.ndarray) -> np.ndarray:
        return solve(np.asfortranarray(x * sq2)) * sq2

    if block is None:
        block = 4 if V <= 40_000 else 8
    report["block"] = int(block)
    rng = np.random.default_rng(seed)
    max_dim = min(V, max(6 * k, k + 64))
    try:
        if "lanczos" not in solvers:
            raise _Skip
        theta, Y, res, dim = _lanczos(apply_w, V, k, tol=tol, max_dim=max_dim, rng=rng, block=block)
        rel = res / np.maximum(np.abs(theta), np.finfo(float).tiny)
        report.update(krylov_dim=int(dim), max_rel_residual=float(rel.max()) if rel.size else 0.0)
        if theta.shape[0] == k and np.all(theta > 0) and float(rel.max()) <= max(tol, 1e-8):
            if float(rel.max()) > tol:
                warnings_.append(f"Lanczos residual {float(rel.max()):.2e} above tol {tol:.0e} (accepted)")
            evals, evecs = sigma + 1.0 / theta, Y / sq[:, None]
            report["refined"] = _refine_small(A, mass, evals, evecs, _refine_limit(sigma, lam_weyl))
            report.update(solver="lanczos", seconds=time.perf_counter() - t0)
            return _finish(evals, evecs, report)
        warnings_.append(
            f"Lanczos did not converge (dimension {dim}, max relative residual {float(rel.max()):.2e}); trying ARPACK"
        )
    except _Skip:
        pass
    except OperatorError as exc:
        warnings_.append(f"Lanczos failed ({exc}); trying ARPACK")

    try:
        if "arpack" not in solvers:
            raise _Skip
        op = sla.LinearOperator((V, V), matvec=solve, dtype=np.float64)
        ncv = min(V, max(2 * k + 1, k + 40))
        evals, evecs = sla.eigsh(
            A, k=k, M=sp.diags(mass), sigma=sigma, OPinv=op, ncv=ncv, maxiter=max(300, 10 * k), which="LM"
        )
        if np.all(np.isfinite(evals)) and np.all(np.isfinite(evecs)):
            # eigsh's vectors are M-orthonormal already; renormalise against round-off.
            norms = np.sqrt(np.einsum("ij,ij->j", evecs, mass[:, None] * evecs))
            evals, evecs = np.array(evals, dtype=np.float64), evecs / norms
            report["refined"] = _refine_small(A, mass, evals, evecs, _refine_limit(sigma, lam_weyl))
            report.update(solver="arpack", seconds=time.perf_counter() - t0)
            return _finish(evals, evecs, report)
        warnings_.append("ARPACK returned non-finite values")
    except _Skip:
        pass
    except (sla.ArpackNoConvergence, sla.ArpackError, ValueError, RuntimeError) as exc:
        warnings_.append(f"ARPACK failed ({type(exc).__name__}: {exc})")

    if "dense" in solvers and V <= DENSE_FALLBACK_MAX_VERTICES:
        evals, evecs = _dense_with_retries(A, mass, min(k, V), sigma, report)
        warnings_.append("fell back to the dense eigen-solver")
        report.update(solver="dense", seconds=time.perf_counter() - t0)
        return _finish(evals, evecs, report)
    raise OperatorError(
        f"eigen-solve did not converge for V={V}, k={k} ({'; '.join(warnings_)}). "
        "Repair the mesh (scantalk inspect / repair) or try method='robust'."
    )


def _dense_with_retries(
    A: sp.spmatrix, mass: np.ndarray, k: int, sigma: float, report: dict[str, Any]
) -> tuple[np.ndarray, np.ndarray]:
    last: Exception | None = None
    for attempt in range(3):
        s = sigma * (10.0 ** attempt)
        try:
            evals, evecs = _dense(A, mass, k, s)
            report["sigma"] = float(s)
            lam_weyl = 4.0 * math.pi * k / float(mass.sum())
            report["refined"] = _refine_small(A, mass, evals, evecs, _refine_limit(s, lam_weyl))
            return evals, evecs
        except (la.LinAlgError, OperatorError, ValueError) as exc:
            last = exc
            report["warnings"].append(f"dense solve with sigma={s:.3g} failed ({exc})")
    raise OperatorError(f"dense eigen-solve failed: {last}")
