"""The DiffusionNet operators of one mesh as torch tensors (:class:`TorchOperators`) and the one
stacked sparse gradient product [grad_x; grad_y] @ x with its backward. No operator is ever densified.

Units: the operators are in the mesh's units (metres in the VOCA frame).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from scantalk.errors import OperatorError

__all__ = ["TorchOperators", "StackedGradient", "SparseLike"]

SparseLike = Any  # scipy sparse matrix, torch sparse tensor, or (rows, cols, vals) COO triplets

try:  # y += A @ X into a caller's buffer (scipy's compiled kernel behind csr @ dense); optional fast path
    from scipy.sparse._sparsetools import csr_matvecs as _csr_matvecs
except ImportError:  # pragma: no cover - older/newer scipy layouts
    _csr_matvecs = None


def _to_scipy_csr(g: SparseLike, n: int, name: str) -> sp.csr_matrix:
    """Any supported sparse description -> scipy CSR (n, n) float64, canonical (sorted, summed)."""
    if isinstance(g, tuple) and len(g) == 3:
        rows, cols, vals = (np.asarray(a) for a in g)
        if not (rows.shape == cols.shape == vals.shape) or rows.ndim != 1:
            raise OperatorError(f"{name}: COO triplets must be three 1-D arrays of equal length")
        m = sp.coo_matrix((vals.astype(np.float64), (rows.astype(np.int64), cols.astype(np.int64))), shape=(n, n))
    elif sp.issparse(g):
        m = g
    elif isinstance(g, torch.Tensor) and g.layout in (torch.sparse_coo, torch.sparse_csr):
        c = g.detach().cpu().to_sparse_coo().coalesce()
        idx = c.indices().numpy()
        m = sp.coo_matrix((c.values().double().numpy(), (idx[0], idx[1])), shape=tuple(c.shape))
    else:
        raise OperatorError(
            f"{name}: expected a scipy sparse matrix, a torch sparse tensor or (rows, cols, vals); "
            f"got {type(g).__name__} (dense operators are not accepted: they would be V x V)"
        )
    if m.shape != (n, n):
        raise OperatorError(f"{name}: shape {m.shape} does not match the {n} vertices of the mass vector")
    m = sp.csr_matrix(m, dtype=np.float64)
    m.sum_duplicates()
    m.sort_indices()
    if not np.all(np.isfinite(m.data)):
        raise OperatorError(f"{name}: contains NaN or infinite values")
    return m


def _csr_to_torch(m: sp.csr_matrix, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    with warnings.catch_warnings():  # "sparse CSR support is in beta" / invariant-check notices
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(
            torch.from_numpy(m.indptr.astype(np.int64)),
            torch.from_numpy(m.indices.astype(np.int64)),
            torch.from_numpy(m.data).to(dtype),
            size=m.shape,
            device=device,
        )


class TorchOperators:
    """The DiffusionNet operators of one mesh, as torch tensors ready for the network.

    Attributes:
        mass: (V,) lumped vertex areas (unit^2).
        evals: (k,) Laplace eigenvalues (1/unit^2), ascending.
        evecs: (V, k) M-orthonormal eigenvectors (columns).
        grad_x, grad_y: (V, V) torch sparse CSR, real and imaginary part of the tangent gradient
            (1/unit). Never dense.
        evecs_t_mass: (k, V) = (evecs * mass[:, None]).T, precomputed in float64 (projection matrix).

    Construct with :meth:`from_surface` (a ``scantalk.geometry.operators.SurfaceOperators``) or
    :meth:`from_arrays` (plain numpy arrays / scipy or torch sparse matrices / COO triplets).
    """

    def __init__(
        self,
        mass: np.ndarray,
        evals: np.ndarray,
        evecs: np.ndarray,
        grad_x: sp.csr_matrix,
        grad_y: sp.csr_matrix,
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        self._np = (mass, evals, evecs, grad_x, grad_y)  # float64 originals, for .to()
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = dtype
        self.mass = torch.from_numpy(mass).to(device=self.device, dtype=dtype)
        self.evals = torch.from_numpy(evals).to(device=self.device, dtype=dtype)
        self.evecs = torch.from_numpy(np.ascontiguousarray(evecs)).to(device=self.device, dtype=dtype)
        self.evecs_t_mass = (
            torch.from_numpy(np.ascontiguousarray((evecs * mass[:, None]).T)).to(device=self.device, dtype=dtype)
        )
        self.grad_x = _csr_to_torch(grad_x, dtype, self.device)
        self.grad_y = _csr_to_torch(grad_y, dtype, self.device)
        # Stacked [grad_x; grad_y] (2V, V) and its transpose (for backward).
        stack = sp.vstack([grad_x, grad_y], format="csr")
        stack.sort_indices()
        stack_t = stack.T.tocsr()
        stack_t.sort_indices()
        np_dtype = {torch.float32: np.float32, torch.float64: np.float64}.get(dtype)
        self._use_scipy = self.device.type == "cpu" and np_dtype is not None
        self._tiles: dict[tuple[int, int], sp.csr_matrix] = {}
        if self._use_scipy:
            self._stack = stack.astype(np_dtype)
            self._stack_t = stack_t.astype(np_dtype)
        else:
            self._stack = _csr_to_torch(stack, dtype, self.device)
            self._stack_t = _csr_to_torch(stack_t, dtype, self.device)

    # -- construction ----------------------------------------------------------------------------

    @classmethod
    def from_arrays(
        cls,
        mass: np.ndarray | torch.Tensor,
        evals: np.ndarray | torch.Tensor,
        evecs: np.ndarray | torch.Tensor,
        grad_x: SparseLike,
        grad_y: SparseLike,
        *,
        k_eig: int | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> TorchOperators:
        """Build from plain arrays.

        Args:
            mass: (V,) vertex areas; evals: (k,); evecs: (V, k).
            grad_x, grad_y: (V, V) scipy sparse, torch sparse, or COO triplets (rows, cols, vals).
            k_eig: keep only the first ``k_eig`` eigenpairs (default: all).
        Raises:
            OperatorError: inconsistent shapes, non-finite values, dense gradient matrices.
        """

        def arr(a: Any, name: str) -> np.ndarray:
            if isinstance(a, torch.Tensor):
                a = a.detach().cpu().numpy()
            out = np.asarray(a, dtype=np.float64)
            if not np.all(np.isfinite(out)):
                raise OperatorError(f"operator {name} contains NaN or infinite values")
            return out

        m, lam, phi = arr(mass, "mass"), arr(evals, "evals"), arr(evecs, "evecs")
        if m.ndim != 1:
            raise OperatorError(f"mass must have shape (V,), got {m.shape}")
        n = m.shape[0]
        if lam.ndim != 1 or phi.ndim != 2 or phi.shape != (n, lam.shape[0]):
            raise OperatorError(f"evals {lam.shape} / evecs {phi.shape} do not match mass ({n},): expected (k,) and (V, k)")
        if k_eig is not None:
            if k_eig < 1 or k_eig > lam.shape[0]:
                raise OperatorError(f"k_eig={k_eig} requested but the operators hold {lam.shape[0]} eigenpairs")
            lam, phi = lam[:k_eig], phi[:, :k_eig]
        gx = _to_scipy_csr(grad_x, n, "grad_x")
        gy = _to_scipy_csr(grad_y, n, "grad_y")
        return cls(m, lam.copy(), np.ascontiguousarray(phi), gx, gy, device=device, dtype=dtype)

    @classmethod
    def from_surface(
        cls,
        ops: Any,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        *,
        k_eig: int | None = None,
    ) -> TorchOperators:
        """Build from a ``SurfaceOperators`` (fields ``mass``, ``evals``, ``evecs``, ``grad_x``, ``grad_y``)."""
        try:
            fields = (ops.mass, ops.evals, ops.evecs, ops.grad_x, ops.grad_y)
        except AttributeError as exc:
            raise OperatorError(f"not a SurfaceOperators object ({type(ops).__name__}): {exc}") from exc
        return cls.from_arrays(*fields, k_eig=k_eig, device=device, dtype=dtype)

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> TorchOperators:
        """The same operators on another device / dtype (rebuilt from the float64 originals)."""
        device = torch.device(device) if device is not None else self.device
        dtype = dtype if dtype is not None else self.dtype
        if device == self.device and dtype == self.dtype:
            return self
        return TorchOperators(*self._np, device=device, dtype=dtype)

    # -- properties ------------------------------------------------------------------------------

    @property
    def num_vertices(self) -> int:
        """V."""
        return int(self.mass.shape[0])

    @property
    def k_eig(self) -> int:
        """Number of eigenpairs k."""
        return int(self.evals.shape[0])

    # -- products --------------------------------------------------------------------------------

    def _stack_apply(self, x: torch.Tensor, transpose: bool) -> torch.Tensor:
        m = self._stack_t if transpose else self._stack
        if self._use_scipy:
            out = m @ x.detach().contiguous().numpy()
            return torch.from_numpy(np.ascontiguousarray(out))
        return m @ x.contiguous()

    def stacked_gradient_into(self, x: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """out (2V, n) = [grad_x; grad_y] @ x for x (V, n), without allocating (inference only)."""
        if self._use_scipy and _csr_matvecs is not None and x.is_contiguous() and out.is_contiguous():
            m = self._stack
            out.zero_()
            xn, yn = x.detach().numpy(), out.detach().numpy()
            _csr_matvecs(m.shape[0], m.shape[1], xn.shape[1], m.indptr, m.indices, m.data, xn.ravel(), yn.ravel())
            return out
        out.copy_(self._stack_apply(x, transpose=False))
        return out

    @property
    def supports_tiled_gradient(self) -> bool:
        """Whether :meth:`tile_gradient_into` runs the compiled row-block kernel (CPU, scipy available)."""
        return self._use_scipy and _csr_matvecs is not None

    def tile_gradient_into(self, start: int, stop: int, x: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """out (2(stop-start), n) = [grad_x[start:stop]; grad_y[start:stop]] @ x for x (V, n) (inference only).

        The row blocks are sliced once per (start, stop) and cached.
        """
        key = (start, stop)
        m = self._tiles.get(key)
        if m is None:
            m = sp.vstack([self._stack[start:stop], self._stack[self.num_vertices + start:self.num_vertices + stop]],
                          format="csr")
            m.sort_indices()
            if len(self._tiles) > 4096:  # bound the cache (many distinct chunk sizes)
                self._tiles.clear()
            self._tiles[key] = m
        out.zero_()
        xn, yn = x.detach().numpy(), out.detach().numpy()
        _csr_matvecs(m.shape[0], m.shape[1], xn.shape[1], m.indptr, m.indices, m.data, xn.ravel(), yn.ravel())
        return out

    def gradients(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(grad_x @ x, grad_y @ x) for x (V, n), with ONE sparse product (differentiable in x)."""
        out = StackedGradient.apply(x, self)
        n = self.num_vertices
        return out[:n], out[n:]


class StackedGradient(torch.autograd.Function):
    """y = [grad_x; grad_y] @ x (2V, n); backward uses the precomputed transpose."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, ops: TorchOperators) -> torch.Tensor:  # type: ignore[override]
        ctx.ops = ops
        return ops._stack_apply(x, transpose=False)

    @staticmethod
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[torch.Tensor, None]:  # type: ignore[override]
        return ctx.ops._stack_apply(grad_out, transpose=True), None
