"""DiffusionNet operators: golden parity, properties, method choice, bad input, fuzz."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from scantalk.errors import MeshError, OperatorError, ScanTalkError
from scantalk.geometry import eigen
from scantalk.geometry.operators import (
    SurfaceOperators,
    compute_operators,
    cotan_laplacian,
    gradient_operators,
    tangent_frames,
    vertex_mass,
    vertex_normals,
)
from tests.support.meshes import grid_mesh, icosphere

GOLDEN = ["FLAME_sample", "mediapipe_canonical", "sfm_mean_3448"]


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(np.asarray(b)).max())


def _assert_finite(ops: SurfaceOperators) -> None:
    for name in ("mass", "evals", "evecs", "frames"):
        assert np.all(np.isfinite(getattr(ops, name))), name
    for name in ("laplacian", "grad_x", "grad_y"):
        m = getattr(ops, name)
        assert isinstance(m, sp.csr_matrix)
        assert np.all(np.isfinite(m.data)), name
    assert np.all(ops.mass > 0)
    assert np.all(ops.evals >= 0)


# ------------------------------------------------------------------------------------- golden


@pytest.fixture(scope="module")
def golden_ops():
    """compute_operators on each golden mesh, once per module (None where ../shared is absent)."""
    cache: dict[str, tuple[dict, SurfaceOperators]] = {}

    def get(name: str, path):
        if name not in cache:
            with np.load(path) as z:
                d = {k: z[k] for k in z.files}
            cache[name] = (d, compute_operators(d["verts"], d["faces"], 128))
        return cache[name]

    return get


@pytest.mark.shared
@pytest.mark.parametrize("name", GOLDEN)
def test_operators_parity_laplacian_mass_frames(name, shared_file, golden_ops):
    d, ops = golden_ops(name, shared_file(f"parity/operators_{name}.npz"))
    v, f = d["verts"], d["faces"]
    assert ops.method == "cotan" and ops.eps_mode == "reference" and ops.k_eig == 128
    # L: pattern, float32-rounded values exactly, our own numpy construction to 1e-10.
    L = ops.laplacian.tocoo()
    np.testing.assert_array_equal(L.row, d["L_rows"])
    np.testing.assert_array_equal(L.col, d["L_cols"])
    np.testing.assert_array_equal(L.data, d["L_vals"])
    Lnp = cotan_laplacian(v, f).tocoo()
    np.testing.assert_array_equal(Lnp.row, d["L_rows"])
    np.testing.assert_array_equal(Lnp.col, d["L_cols"])
    np.testing.assert_allclose(Lnp.data, d["L_vals_f64"], rtol=1e-10, atol=1e-12 * np.abs(d["L_vals_f64"]).max())
    np.testing.assert_allclose(ops.mass, d["mass"], rtol=1e-10, atol=0)
    np.testing.assert_allclose(vertex_mass(v, f), d["mass"], rtol=1e-10, atol=0)
    np.testing.assert_allclose(ops.frames, d["frames"], rtol=1e-10, atol=1e-12)


@pytest.mark.shared
@pytest.mark.parametrize("name", GOLDEN)
def test_operators_parity_gradients(name, shared_file, golden_ops):
    d, ops = golden_ops(name, shared_file(f"parity/operators_{name}.npz"))
    v, f = d["verts"], d["faces"]
    normals, nbad = vertex_normals(v, f)
    assert nbad == 0
    frames = tangent_frames(normals)
    L = cotan_laplacian(v, f).tocoo()
    gx, gy = gradient_operators(v, frames, L.row, L.col)
    for ours64, ours32, key in ((gx, ops.grad_x, "gradX"), (gy, ops.grad_y, "gradY")):
        c64, c32 = ours64.tocoo(), ours32.tocoo()
        for c in (c64, c32):
            np.testing.assert_array_equal(c.row, d[f"{key}_rows"])
            np.testing.assert_array_equal(c.col, d[f"{key}_cols"])
        ref64 = d[f"{key}_vals_f64"]
        scale = np.abs(ref64).max()
        assert _rel(c64.data, ref64) < 1e-10
        np.testing.assert_allclose(c64.data, ref64, rtol=1e-10, atol=1e-10 * scale)
        # float32 rounding equal, except entries that are pure cancellation residue (the
        # diagonal of a symmetric 1-ring, |value| ~ 1e-17 * max, where the reference's own
        # summation order decides the last bits).
        ref32 = d[f"{key}_vals"]
        meaningful = np.abs(ref64) > 1e-9 * scale
        assert meaningful.mean() > 0.95
        np.testing.assert_array_equal(c32.data[meaningful], ref32[meaningful])
        np.testing.assert_allclose(c32.data[~meaningful], ref32[~meaningful], rtol=0, atol=1e-9 * scale)


@pytest.mark.shared
@pytest.mark.parametrize("name", GOLDEN)
def test_operators_parity_eigenbasis(name, shared_file, golden_ops):
    d, ops = golden_ops(name, shared_file(f"parity/operators_{name}.npz"))
    ref = d["evals"]
    assert ops.evals.shape == (128,) and ops.evecs.shape == (d["verts"].shape[0], 128)
    assert _rel(ops.evals, ref) < 1e-9
    # Per entry 1e-9 except the near-null eigenvalues (one per component, ~1e-8 * V / area):
    # those are set by the 1e-8 shift and by the round-off of L's row sums, ~1e-9..1e-8 relative.
    big = ref > 1e-6 * ref.max()
    np.testing.assert_allclose(ops.evals[big], ref[big], rtol=1e-9)
    np.testing.assert_allclose(ops.evals[~big], ref[~big], rtol=1e-7)
    # M-orthonormal
    gram = ops.evecs.T @ (ops.mass[:, None] * ops.evecs)
    np.testing.assert_allclose(gram, np.eye(128), atol=1e-10)
    # basis-invariant diffusion checks
    X, mass, phi = d["diff_X"], ops.mass, ops.evecs
    spec = phi.T @ (mass[:, None] * X)
    assert _rel(phi @ spec, d["diff_proj"]) < 1e-8
    for t, out in zip(d["diff_t"], d["diff_out"]):
        assert _rel(phi @ (np.exp(-ops.evals * t)[:, None] * spec), out) < 1e-8


# --------------------------------------------------------------------------------- properties


def _loop_gradient(v, frames, L, ridge=1e-5):
    """The reference's per-vertex least squares, written as a plain loop (test oracle)."""
    V = v.shape[0]
    L = L.tocsr()
    gx = np.zeros((V, V))
    gy = np.zeros((V, V))
    for i in range(V):
        nb = [j for j in L.indices[L.indptr[i] : L.indptr[i + 1]] if j != i]
        e = v[nb] - v[i]
        A = np.stack([e @ frames[i, 0], e @ frames[i, 1]], axis=1)
        R = np.zeros((len(nb), len(nb) + 1))
        R[:, 0] = -1
        R[np.arange(len(nb)), np.arange(len(nb)) + 1] = 1
        S = np.linalg.inv(A.T @ A + ridge * np.eye(2)) @ A.T @ R
        cols = [i] + nb
        gx[i, cols] += S[0]
        gy[i, cols] += S[1]
    return gx, gy


def test_vectorised_gradient_matches_the_per_vertex_loop():
    v, f = icosphere(2, 0.1)
    normals, _ = vertex_normals(v, f)
    frames = tangent_frames(normals)
    L = cotan_laplacian(v, f)
    coo = L.tocoo()
    gx, gy = gradient_operators(v, frames, coo.row, coo.col)
    rx, ry = _loop_gradient(v, frames, L)
    np.testing.assert_allclose(gx.toarray(), rx, rtol=1e-11, atol=1e-11 * np.abs(rx).max())
    np.testing.assert_allclose(gy.toarray(), ry, rtol=1e-11, atol=1e-11 * np.abs(ry).max())


def test_sphere_operators_shapes_and_spectrum(sphere):
    v, f = sphere  # 642 vertices, radius 0.1 m
    ops = compute_operators(v, f, 32)
    _assert_finite(ops)
    V = v.shape[0]
    assert ops.method == "cotan" and ops.k_eig == 32
    assert ops.mass.shape == (V,) and ops.evals.shape == (32,) and ops.evecs.shape == (V, 32)
    assert ops.frames.shape == (V, 3, 3)
    for m in (ops.laplacian, ops.grad_x, ops.grad_y):
        assert m.shape == (V, V) and m.dtype == np.float64
        assert np.array_equal(m.data, m.data.astype(np.float32).astype(np.float64))
    assert np.all(np.diff(ops.evals) >= 0)
    area = 4 * np.pi * 0.1**2
    assert abs(ops.mass.sum() - area) / area < 0.01
    # lambda_0 is the identity shift: 1e-8 * V / area; then l(l+1)/r^2 = 200 (x3), 600 (x5)
    assert abs(ops.evals[0] - 1e-8 * V / ops.mass.sum()) / ops.evals[0] < 1e-3
    np.testing.assert_allclose(ops.evals[1:4], 200.0, rtol=0.02)
    np.testing.assert_allclose(ops.evals[4:9], 600.0, rtol=0.03)
    # frames: orthonormal-ish rows, normal pointing outwards on this sphere
    assert np.all(np.einsum("ij,ij->i", ops.frames[:, 2], v) > 0)
    np.testing.assert_allclose(np.einsum("vi,vi->v", ops.frames[:, 0], ops.frames[:, 2]), 0, atol=1e-12)


def test_gradient_of_a_linear_field_on_a_flat_grid():
    v, f = grid_mesh(12, 1.0)  # spacing 0.09 m: the 1e-5 ridge is small against A^T A
    ops = compute_operators(v, f, 16)
    field = 2.0 * v[:, 0] - 3.0 * v[:, 1]
    gx, gy = ops.grad_x @ field, ops.grad_y @ field
    # in the tangent frame (X = +x, Y = n x X = +y up to the normal's sign)
    X, Y = ops.frames[:, 0], ops.frames[:, 1]
    exp_x = X @ np.array([2.0, -3.0, 0.0])
    exp_y = Y @ np.array([2.0, -3.0, 0.0])
    np.testing.assert_allclose(gx, exp_x, rtol=0.01, atol=0.01)
    np.testing.assert_allclose(gy, exp_y, rtol=0.01, atol=0.01)


def test_lanczos_matches_the_dense_solver_and_the_arpack_fallback():
    v, f = grid_mesh(34, 0.2)  # 1156 vertices: above the dense threshold
    L = cotan_laplacian(v, f)
    m = vertex_mass(v, f)
    A = (L + 1e-8 * sp.identity(v.shape[0])).tocsc()
    lz = eigen.solve_lowest_eigenpairs(A, m, 24)
    dn = eigen.solve_lowest_eigenpairs(A, m, 24, dense_max_vertices=10**6)
    ar = eigen.solve_lowest_eigenpairs(A, m, 24, solvers=("arpack",))
    assert lz.report["solver"] == "lanczos" and dn.report["solver"] == "dense"
    assert ar.report["solver"] == "arpack"
    for r in (lz, ar):
        np.testing.assert_allclose(r.evals, dn.evals, rtol=1e-9, atol=1e-9 * dn.evals.max())
        proj = r.evecs @ (r.evecs.T * m)
        proj_d = dn.evecs @ (dn.evecs.T * m)
        assert _rel(proj, proj_d) < 1e-7


def test_eigen_solver_failures_fall_back_then_raise(monkeypatch):
    v, f = grid_mesh(34, 0.2)
    L = cotan_laplacian(v, f)
    m = vertex_mass(v, f)
    A = (L + 1e-8 * sp.identity(v.shape[0])).tocsc()

    def broken_eigsh(*args, **kwargs):
        raise eigen.sla.ArpackNoConvergence("no", np.zeros(0), np.zeros((0, 0)))

    monkeypatch.setattr(eigen.sla, "eigsh", broken_eigsh)
    r = eigen.solve_lowest_eigenpairs(A, m, 8, solvers=("arpack", "dense"))
    assert r.report["solver"] == "dense"
    assert any("dense" in w for w in r.report["warnings"])
    monkeypatch.setattr(eigen, "DENSE_FALLBACK_MAX_VERTICES", 100)
    with pytest.raises(OperatorError, match="did not converge"):
        eigen.solve_lowest_eigenpairs(A, m, 8, solvers=("arpack", "dense"))
    # Lanczos that cannot meet its tolerance within the bounded Krylov dimension falls back too
    r2 = eigen.solve_lowest_eigenpairs(A, m, 8, tol=1e-300, solvers=("lanczos", "arpack", "dense"))
    assert r2.report["solver"] in ("lanczos",)  # accepted at the 1e-8 floor, with a warning
    assert any("accepted" in w for w in r2.report["warnings"])
    with pytest.raises(OperatorError):
        eigen.solve_lowest_eigenpairs(A, np.full(v.shape[0], np.nan), 8)


def test_relative_eps_mode_is_scale_and_translation_equivariant(sphere):
    v, f = sphere
    base = compute_operators(v, f, 16, eps_mode="relative")
    s, t = 1000.0, np.array([1e3, -2e3, 5e2])  # metres -> millimetres, scanner offset
    moved = compute_operators(v * s + t, f, 16, eps_mode="relative")
    assert base.eps_mode == moved.eps_mode == "relative"
    np.testing.assert_allclose(moved.mass, base.mass * s**2, rtol=1e-9)
    np.testing.assert_allclose(moved.evals[1:], base.evals[1:] / s**2, rtol=1e-7)
    np.testing.assert_allclose(moved.frames, base.frames, atol=1e-9)
    np.testing.assert_allclose(moved.grad_x.toarray(), base.grad_x.toarray() / s, rtol=1e-6, atol=1e-6 * abs(base.grad_x).max() / s)
    # the reference mode is NOT scale-equivariant (absolute epsilons), which is why both exist
    small = 0.02  # a 2 mm sphere: edges ~0.2 mm, the 1e-5 m^2 ridge dominates A^T A
    ref_small = compute_operators(v * small, f, 16)
    ref_mm = compute_operators(v * s, f, 16)
    ratio = (abs(ref_small.grad_x).max() * small) / (abs(ref_mm.grad_x).max() * s)
    assert ratio < 0.5
    rel_small = compute_operators(v * small, f, 16, eps_mode="relative")
    np.testing.assert_allclose(rel_small.evals[1:], base.evals[1:] / small**2, rtol=1e-7)


def test_auto_method_choice_is_reported():
    v, f = icosphere(2, 0.1)
    assert compute_operators(v, f, 8).method == "cotan"
    # non-manifold: a fin triangle on an existing edge
    a, b = f[0, 0], f[0, 1]
    v2 = np.vstack([v, [[0.2, 0.2, 0.2]]])
    f2 = np.vstack([f, [[a, b, v.shape[0]]]])
    ops = compute_operators(v2, f2, 8)
    assert ops.method == "robust" and "non-manifold" in ops.report["method_reason"]
    _assert_finite(ops)
    # degenerate face (repeated index) and a collinear sliver
    f3 = np.vstack([f, [[0, 0, 1]], [[f[1, 0], f[1, 1], f[1, 1]]]])
    ops3 = compute_operators(v, f3, 8)
    assert ops3.method == "robust" and ops3.report["defects"]["degenerate_faces"] == 2
    _assert_finite(ops3)
    # forced cotan on the clean mesh agrees with auto; forced robust is a different operator
    rob = compute_operators(v, f, 8, method="robust")
    assert rob.method == "robust"
    _assert_finite(rob)


def test_point_cloud_operators():
    v, _ = icosphere(3, 0.1)
    ops = compute_operators(v, None, 16)
    assert ops.method == "robust_cloud" and ops.report["method_reason"].startswith("no faces")
    _assert_finite(ops)
    assert ops.grad_x.shape == (v.shape[0], v.shape[0])
    assert np.all(np.diff(ops.grad_x.indptr) == 31)  # 30 neighbours + the diagonal
    # PCA normals of a sphere are radial (up to sign)
    cos = np.abs(np.einsum("ij,ij->i", ops.frames[:, 2], v / np.linalg.norm(v, axis=1, keepdims=True)))
    assert cos.min() > 0.99
    np.testing.assert_allclose(ops.evals[1:4], 200.0, rtol=0.1)
    # an empty face array is a point cloud too
    assert compute_operators(v, np.zeros((0, 3), np.int64), 8).method == "robust_cloud"


def test_k_is_clamped_with_a_warning():
    v, f = icosphere(0, 1.0)  # 12 vertices
    ops = compute_operators(v, f, 128)
    assert ops.k_eig == 12 and ops.evals.shape == (12,)
    assert any("clamped" in w for w in ops.warnings)
    _assert_finite(ops)


def test_float32_and_fortran_inputs_give_float64_operators():
    v, f = icosphere(2, 0.1)
    a = compute_operators(v.astype(np.float32), f.astype(np.int32), 8)
    b = compute_operators(np.asfortranarray(v.astype(np.float32).astype(np.float64)), np.asfortranarray(f), 8)
    assert a.mass.dtype == np.float64 and a.evecs.dtype == np.float64
    np.testing.assert_array_equal(a.mass, b.mass)
    np.testing.assert_array_equal(a.grad_x.data, b.grad_x.data)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda v, f: (np.where(np.arange(v.size).reshape(v.shape) == 7, np.nan, v), f), "NaN"),
        (lambda v, f: (np.where(np.arange(v.size).reshape(v.shape) == 7, np.inf, v), f), "NaN or infinite"),
        (lambda v, f: (v, np.vstack([f, [[0, 1, v.shape[0]]]])), "indices must lie"),
        (lambda v, f: (v, np.vstack([f, [[0, -1, 2]]])), "indices must lie"),
        (lambda v, f: (v[:3], np.array([[0, 1, 2]])), "too few"),
        (lambda v, f: (v[:1], None), "too few"),
        (lambda v, f: (v, f[:1]), "too few"),
        (lambda v, f: (v[:, :2], f), "shape"),
        (lambda v, f: (v, f[:, :2]), "shape"),
        (lambda v, f: (v, f + 0.5), "integers"),
        (lambda v, f: (np.zeros_like(v), f), None),
    ],
)
def test_bad_input_raises_a_clear_error(make, match):
    v, f = icosphere(1, 1.0)
    bv, bf = make(v, f)
    with pytest.raises(ScanTalkError) as info:
        compute_operators(bv, bf, 8)
    if match:
        assert match in str(info.value)
    assert isinstance(info.value, (MeshError, OperatorError))


def test_bad_arguments():
    v, f = icosphere(1, 1.0)
    with pytest.raises(OperatorError, match="method"):
        compute_operators(v, f, 8, method="magic")  # type: ignore[arg-type]
    with pytest.raises(OperatorError, match="eps_mode"):
        compute_operators(v, f, 8, eps_mode="metric")  # type: ignore[arg-type]
    with pytest.raises(OperatorError, match="k_eig"):
        compute_operators(v, f, 0)


def _corruptions(rng: np.random.Generator):
    v0, f0 = icosphere(2, 0.1)
    V = v0.shape[0]
    yield "clean", v0, f0
    yield "duplicated vertices (seam)", np.vstack([v0, v0[:20]]), np.where(f0 < 20, f0 + (f0 % 2) * V, f0)
    yield "unreferenced vertices", np.vstack([v0, rng.normal(size=(7, 3))]), f0
    yield "collapsed vertices", np.where((np.arange(V) % 9 == 0)[:, None], v0[0], v0), f0
    yield "repeated-index faces", v0, np.vstack([f0, f0[:10][:, [0, 0, 1]]])
    yield "duplicate faces", v0, np.vstack([f0, f0[:30]])
    yield "flipped faces", v0, np.where((np.arange(len(f0)) % 3 == 0)[:, None], f0[:, ::-1], f0)
    yield "holes", v0, f0[rng.random(len(f0)) > 0.3]
    yield "noise", v0 + rng.normal(scale=0.02, size=v0.shape), f0
    yield "micro scale", v0 * 1e-7, f0
    yield "huge scale", v0 * 1e7, f0
    yield "offset", v0 + 1e5, f0
    yield "flat", v0 * np.array([1.0, 1.0, 0.0]), f0
    yield "two triangles", np.eye(4, 3), np.array([[0, 1, 2], [0, 2, 3]])
    yield "tetrahedron", np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]), np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    yield "random soup", rng.normal(size=(40, 3)), rng.integers(0, 40, size=(60, 3))
    yield "cloud", v0, None
    yield "cloud with duplicates", np.vstack([v0, v0]), None
    yield "tiny cloud", rng.normal(size=(5, 3)), None
    yield "collinear cloud", np.outer(np.arange(10.0), [1.0, 2.0, 3.0]), None
    yield "all coincident", np.zeros((10, 3)), None


@pytest.mark.parametrize("eps_mode", ["reference", "relative"])
def test_fuzz_never_nan_result_or_clear_error(eps_mode):
    rng = np.random.default_rng(1234)
    outcomes = {}
    for label, v, f in _corruptions(rng):
        for method in ("auto", "cotan", "robust"):
            if f is None and method == "cotan":
                continue
            try:
                ops = compute_operators(v, f, 16, method=method, eps_mode=eps_mode)
            except ScanTalkError as exc:
                assert str(exc), label
                outcomes[(label, method)] = type(exc).__name__
                continue
            _assert_finite(ops)
            outcomes[(label, method)] = ops.method
    assert outcomes[("clean", "auto")] == "cotan"
    assert outcomes[("repeated-index faces", "auto")] == "robust"
    assert outcomes[("cloud", "auto")] == "robust_cloud"
    assert outcomes[("all coincident", "auto")] in ("MeshError", "OperatorError")
    # most corruptions still give operators
    assert sum(o in ("cotan", "robust", "robust_cloud") for o in outcomes.values()) > 0.7 * len(outcomes)


def test_nested_dissection_factor_matches_a_direct_solve(monkeypatch):
    v, f = grid_mesh(30, 1.0)  # 900 vertices
    L = cotan_laplacian(v, f)
    m = vertex_mass(v, f)
    K = (L + 1e-8 * sp.identity(v.shape[0]) + 0.1 * sp.diags(m)).tocsc()
    perm = eigen.nested_dissection_order(K, v, leaf=16)
    np.testing.assert_array_equal(np.sort(perm), np.arange(v.shape[0]))
    monkeypatch.setattr(eigen, "ND_MIN_VERTICES", 0)
    solve = eigen._factor(K, v)
    b = np.random.default_rng(0).standard_normal((v.shape[0], 3))
    np.testing.assert_allclose(K @ solve(b), b, atol=1e-8 * np.abs(b).max())
    np.testing.assert_allclose(K @ solve(b[:, 0]), b[:, 0], atol=1e-8 * np.abs(b).max())
    # and end to end: the Lanczos solve on the nested-dissection factor
    A = (L + 1e-8 * sp.identity(v.shape[0])).tocsc()
    nd = eigen.solve_lowest_eigenpairs(A, m, 12, points=v, dense_max_vertices=0)
    dn = eigen.solve_lowest_eigenpairs(A, m, 12, dense_max_vertices=10**6)
    assert nd.report["solver"] == "lanczos"
    np.testing.assert_allclose(nd.evals, dn.evals, rtol=1e-9, atol=1e-9 * dn.evals.max())


def test_blas_threads_are_limited_and_restored(monkeypatch):
    handles = eigen._blas_handles()
    assert handles, "numpy/scipy ship OpenBLAS: its thread-count entry points should be found"
    before = [g() for _, g in handles]
    with eigen.limit_blas_threads(1):
        assert all(g() == 1 for _, g in handles)
    assert [g() for _, g in handles] == before
    monkeypatch.setenv("SCANTALK_BLAS_THREADS", "3")
    assert eigen.default_blas_threads() == 3
    monkeypatch.setenv("SCANTALK_BLAS_THREADS", "none")
    assert eigen.default_blas_threads() is None
    monkeypatch.delenv("SCANTALK_BLAS_THREADS")
    assert eigen.default_blas_threads() == 1


def test_per_component_solve_equals_the_whole_problem():
    a_v, a_f = icosphere(3, 0.1)
    b_v, b_f = icosphere(3, 0.03)  # a small "eyeball": only its null mode is below the cut
    v = np.vstack([a_v, b_v + 1.0, [[5.0, 5.0, 5.0]]])  # plus one isolated vertex
    f = np.vstack([a_f, b_f + a_v.shape[0]])
    L = cotan_laplacian(v, f)
    m = vertex_mass(v, f)
    A = (L + 1e-8 * sp.identity(v.shape[0])).tocsc()
    split = eigen.solve_lowest_eigenpairs(A, m, 40)
    whole = eigen.solve_lowest_eigenpairs(A, m, 40, dense_max_vertices=10**6)
    assert split.report["solver"].endswith("+components") and split.report["components"] == 3
    assert whole.report["solver"] == "dense"
    np.testing.assert_allclose(split.evals, whole.evals, rtol=1e-9, atol=1e-9 * whole.evals.max())
    P = split.evecs @ (split.evecs.T * m)
    Pw = whole.evecs @ (whole.evecs.T * m)
    assert _rel(P, Pw) < 1e-7
    np.testing.assert_allclose(split.evecs.T @ (m[:, None] * split.evecs), np.eye(40), atol=1e-10)
