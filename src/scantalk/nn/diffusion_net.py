"""DiffusionNet with sparse operators, batched over frames.

The network is the one of Sharp et al. (DiffusionNet, 2022) as ScanTalk uses it: spectral
diffusion with a learned time per channel, rotation-aware spatial-gradient features, a per-vertex
MLP and a residual connection in every block, a first and a last linear layer. Parameter names
are exactly those of the reference implementation (``first_lin``, ``last_lin``,
``block_{i}.diffusion.diffusion_time``, ``block_{i}.gradient_features.A_re/A_im``,
``block_{i}.mlp.miniMLP_mlp_layer_00{0,1,2}``), so published weights load unchanged.

Batching: a batch (B, V, C) shares ONE set of operators (ScanTalk runs all T frames of a sequence
on one neutral mesh). Inside the network the batch is folded into the channels, i.e. activations
are kept as (V, b, C) so that every block does one dense (k, V) x (V, b*C) GEMM, one
(V, k) x (k, b*C) GEMM and ONE sparse-times-dense product with the stacked gradient operator
[grad_x; grad_y] (2V, V) for the whole chunk. Frames are processed in chunks of ``frame_chunk``
(default 16) so that the working set stays in cache; the cost per frame is constant in T and
linear in V. No operator is ever densified.

Units: the operators are in the mesh's units (metres in the VOCA frame); diffusion times are in
unit^2.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint as _activation_checkpoint

from scantalk.errors import ConfigError, MeshError, OperatorError

__all__ = [
    "DIFFUSION_TIME_MIN",
    "HEAT_COEF_CUTOFF",
    "heat_coefficients",
    "DiffusionNet",
    "DiffusionNetBlock",
    "LearnedTimeDiffusion",
    "MiniMLP",
    "SpatialGradientFeatures",
    "TorchOperators",
]

#: Lower bound of the learned diffusion times (unit^2), as in the reference.
DIFFUSION_TIME_MIN = 1e-8

SparseLike = Any  # scipy sparse matrix, torch sparse tensor, or (rows, cols, vals) COO triplets

try:  # y += A @ X into a caller's buffer (scipy's compiled kernel behind csr @ dense); optional fast path
    from scipy.sparse._sparsetools import csr_matvecs as _csr_matvecs
except ImportError:  # pragma: no cover - older/newer scipy layouts
    _csr_matvecs = None


class _Workspace:
    """Reusable scratch buffers for the inference path (one per forward call).

    ``get(name, shape)`` returns a contiguous tensor of that shape, a view of a flat buffer that grows
    as needed, so that chunks and tiles reuse memory instead of allocating (and page-faulting) anew.
    """

    def __init__(self, device: torch.device, dtype: torch.dtype) -> None:
        self.device, self.dtype = device, dtype
        self._bufs: dict[str, torch.Tensor] = {}

    def get(self, name: str, shape: tuple[int, ...]) -> torch.Tensor:
        n = int(np.prod(shape))
        buf = self._bufs.get(name)
        if buf is None or buf.numel() < n:
            buf = torch.empty(n, device=self.device, dtype=self.dtype)
            self._bufs[name] = buf
        return buf[:n].view(shape)


# ------------------------------------------------------------------------------------------------
# operators
# ------------------------------------------------------------------------------------------------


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
        out = _StackedGradient.apply(x, self)
        n = self.num_vertices
        return out[:n], out[n:]


class _StackedGradient(torch.autograd.Function):
    """y = [grad_x; grad_y] @ x (2V, n); backward uses the precomputed transpose."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, ops: TorchOperators) -> torch.Tensor:  # type: ignore[override]
        ctx.ops = ops
        return ops._stack_apply(x, transpose=False)

    @staticmethod
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[torch.Tensor, None]:  # type: ignore[override]
        return ctx.ops._stack_apply(grad_out, transpose=True), None


#: heat-kernel coefficients below this are set to 0: they are invisible in float32 sums (eps 1.2e-7),
#: and left alone they become denormal numbers (exp(-lambda t) < 1.2e-38 for lambda t > 87, reached
#: on dense meshes), which slow every later GEMM by 3-5x (measured: 105 vs 30 ms per decoder frame
#: on a 10k-vertex mesh).
HEAT_COEF_CUTOFF = 1e-20


def heat_coefficients(evals: torch.Tensor, times: torch.Tensor) -> torch.Tensor:
    """(k, C) spectral heat-kernel coefficients exp(-evals[j] * times[c]), flushed to 0 below 1e-20."""
    c = torch.exp(-evals[:, None] * times[None, :])
    return torch.where(c < HEAT_COEF_CUTOFF, torch.zeros_like(c), c)


class _ClampMinProjected(torch.autograd.Function):
    """max(t, t_min) whose gradient behaves like the reference's in-place clamp (projected gradient).

    The reference clamps the parameter in place before every use, so a parameter at the bound can
    leave it upwards. A plain functional ``clamp`` would block the gradient below the bound, and the
    zero-initialised times would never train. Here the gradient passes wherever t >= t_min, and below
    the bound only when the descent step increases t.
    """

    @staticmethod
    def forward(ctx: Any, t: torch.Tensor, t_min: float) -> torch.Tensor:  # type: ignore[override]
        below = t < t_min
        ctx.save_for_backward(below)
        return torch.where(below, torch.full_like(t, t_min), t)

    @staticmethod
    def backward(ctx: Any, g: torch.Tensor) -> tuple[torch.Tensor, None]:  # type: ignore[override]
        (below,) = ctx.saved_tensors
        return torch.where(below & (g > 0), torch.zeros_like(g), g), None


# ------------------------------------------------------------------------------------------------
# layers
# ------------------------------------------------------------------------------------------------


class MiniMLP(nn.Sequential):
    """Linear -> ReLU -> ... -> Linear (no activation after the last), named like the reference.

    Children: ``{name}_mlp_layer_{i:03d}`` (Linear), ``{name}_mlp_act_{i:03d}`` (ReLU) and, with
    dropout, ``{name}_mlp_layer_dropout_{i:03d}`` (p = 0.5, before every Linear but the first).
    """

    def __init__(self, layer_sizes: Sequence[int], dropout: bool = False, name: str = "miniMLP") -> None:
        super().__init__()
        for i in range(len(layer_sizes) - 1):
            last = i + 2 == len(layer_sizes)
            if dropout and i > 0:
                self.add_module(f"{name}_mlp_layer_dropout_{i:03d}", nn.Dropout(p=0.5))
            self.add_module(f"{name}_mlp_layer_{i:03d}", nn.Linear(layer_sizes[i], layer_sizes[i + 1]))
            if not last:
                self.add_module(f"{name}_mlp_act_{i:03d}", nn.ReLU())


class LearnedTimeDiffusion(nn.Module):
    """Spectral heat diffusion with one learned time per channel (unit^2), clamped >= 1e-8."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.width = width
        self.diffusion_time = nn.Parameter(torch.zeros(width))  # reference init: 0 (-> clamped to 1e-8)

    def times(self) -> torch.Tensor:
        """(C,) the clamped diffusion times actually used."""
        return _ClampMinProjected.apply(self.diffusion_time, DIFFUSION_TIME_MIN)

    def forward(self, x: torch.Tensor, ops: TorchOperators) -> torch.Tensor:
        """x (V, b, C) -> diffused (V, b, C): evecs (exp(-evals t) * (evecs^T (mass * x)))."""
        v, b, c = x.shape
        t = self.times()
        coefs = heat_coefficients(ops.evals, t)  # (k, C)
        spec = (ops.evecs_t_mass @ x.reshape(v, b * c)).view(-1, b, c)  # (k, b, C)
        spec = spec * coefs[:, None, :]
        return (ops.evecs @ spec.view(-1, b * c)).view(v, b, c)


class SpatialGradientFeatures(nn.Module):
    """Rotation-aware gradient features tanh(gx * Re + gy * Im), Re + i Im = (A_re + i A_im)(gx + i gy)."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.width = width
        self.A_re = nn.Linear(width, width, bias=False)
        self.A_im = nn.Linear(width, width, bias=False)

    def complex_weights(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(wx, wy), each (C, 2C), with [Re | Im] = gx @ wx + gy @ wy."""
        w_re_t, w_im_t = self.A_re.weight.t(), self.A_im.weight.t()
        return torch.cat([w_re_t, w_im_t], 1), torch.cat([-w_im_t, w_re_t], 1)

    def forward(self, gx: torch.Tensor, gy: torch.Tensor,
                weights: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """gx, gy (N, C) -> (N, C)."""
        c = self.width
        wx, wy = weights if weights is not None else self.complex_weights()
        both = torch.addmm(torch.mm(gx, wx), gy, wy)  # two GEMMs, no concatenated input
        s = gx * both[:, :c]
        s.addcmul_(gy, both[:, c:])
        return s.tanh_()


class DiffusionNetBlock(nn.Module):
    """x + MLP([x, diffuse(x), gradient_features(grad diffuse(x))]) on (V, b, C) activations.

    Two code paths compute the same function: an autograd-friendly one (training, traces) and an
    inference one (no autograd) that writes into reused buffers and runs the per-vertex part
    (gradient features + MLP) over vertex tiles of about ``row_tile`` rows, so that its working set
    stays in the L2 cache.
    """

    row_tile = 4096

    def __init__(self, width: int, mlp_hidden: Sequence[int], dropout: bool = False) -> None:
        super().__init__()
        self.width = width
        self.diffusion = LearnedTimeDiffusion(width)
        self.gradient_features = SpatialGradientFeatures(width)
        self.mlp = MiniMLP([3 * width, *mlp_hidden, width], dropout=dropout)

    # -- per-vertex part -------------------------------------------------------------------------

    def _pointwise(self, x: torch.Tensor, x_dif: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor,
                   cw: tuple[torch.Tensor, torch.Tensor],
                   h_init: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(x + MLP(concat[x, x_dif, gf]), gf) for (N, C) inputs, without materialising the concatenation.

        ``h_init`` (N, H1), if given, replaces ``x @ W1[:, :C]^T + b1`` (precomputed by the caller).
        """
        c = self.width
        gf = self.gradient_features(gx, gy, cw)
        children = list(self.mlp.children())
        layers = [m for m in children if isinstance(m, nn.Linear)]
        drops = [m for m in children if isinstance(m, nn.Dropout)]  # one before each Linear but the first
        w = layers[0].weight
        if h_init is None:
            h = torch.addmm(layers[0].bias, x, w[:, :c].t())
        else:
            h = h_init
        h.addmm_(x_dif, w[:, c:2 * c].t())
        h.addmm_(gf, w[:, 2 * c:].t())
        if len(layers) == 1:
            return h.add_(x), gf
        for i, lin in enumerate(layers[1:]):
            h = h.relu_()
            if drops:
                h = drops[i](h)
            if i == len(layers) - 2:
                return torch.addmm(x, h, lin.weight.t()).add_(lin.bias), gf
            h = torch.addmm(lin.bias, h, lin.weight.t())
        raise AssertionError("unreachable")

    # -- inference fast path (no autograd): reused buffers, vertex tiles that stay in cache ---------

    def _infer_weights(self) -> dict[str, Any]:
        lins = [m for m in self.mlp.children() if isinstance(m, nn.Linear)]
        c = self.width
        w1 = lins[0].weight
        return {
            "are_t": self.gradient_features.A_re.weight.t(), "aim_t": self.gradient_features.A_im.weight.t(),
            "w1": (w1[:, :c].t(), w1[:, c:2 * c].t(), w1[:, 2 * c:].t(), lins[0].bias),
            "rest": [(m.weight.t(), m.bias) for m in lins[1:]],
        }

    def _pointwise_infer(self, x: torch.Tensor, x_dif: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor,
                         out: torch.Tensor, ws: _Workspace, wts: dict[str, Any],
                         h_init: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """out (N, C) = x + MLP(concat[x, x_dif, gf]) for (N, C) tiles, with no allocation."""
        n, c = x.shape
        bre, bim = ws.get("bre", (n, c)), ws.get("bim", (n, c))
        torch.mm(gx, wts["are_t"], out=bre)
        bre.addmm_(gy, wts["aim_t"], alpha=-1.0)
        torch.mm(gy, wts["are_t"], out=bim)
        bim.addmm_(gx, wts["aim_t"])
        gf = bre.mul_(gx).addcmul_(gy, bim).tanh_()
        w1a_t, w1b_t, w1c_t, b1 = wts["w1"]
        h = ws.get("h0", (n, w1a_t.shape[1]))
        if h_init is None:
            torch.mm(x, w1a_t, out=h)
            h.add_(b1)
        else:  # h_init = (per-vertex part (nv, H) incl. bias, per-frame part (b, H))
            hv, hf = h_init
            torch.add(hv[:, None, :], hf[None, :, :], out=h.view(hv.shape[0], hf.shape[0], -1))
        h.addmm_(x_dif, w1b_t)
        h.addmm_(gf, w1c_t)
        rest = wts["rest"]
        if not rest:
            return out.copy_(h).add_(x)
        for i, (w_t, bias) in enumerate(rest):
            h.relu_()
            if i == len(rest) - 1:
                torch.mm(h, w_t, out=out)
                return out.add_(bias).add_(x)
            h2 = ws.get(f"h{i + 1}", (n, w_t.shape[1]))
            torch.mm(h, w_t, out=h2)
            h = h2.add_(bias)
        raise AssertionError("unreachable")

    def _tile_step(self, b: int) -> int:
        return max(1, self.row_tile // max(1, b))

    def forward_infer(self, x: torch.Tensor, ops: TorchOperators, ws: _Workspace, out: torch.Tensor) -> torch.Tensor:
        """Inference version of :meth:`forward`: x (V, b, C) -> out (V, b, C) (a caller's buffer)."""
        v, b, c = x.shape
        k = ops.k_eig
        coefs = heat_coefficients(ops.evals, self.diffusion.times())
        spec = ws.get("spec", (k, b * c))
        torch.mm(ops.evecs_t_mass, x.view(v, b * c), out=spec)
        spec.view(k, b, c).mul_(coefs[:, None, :])
        xd = ws.get("xd", (v, b * c))
        torch.mm(ops.evecs, spec, out=xd)
        xd3 = xd.view(v, b, c)
        wts = self._infer_weights()
        step = self._tile_step(b)
        tiled_grad = ops.supports_tiled_gradient
        if not tiled_grad:
            g = ops.stacked_gradient_into(xd, ws.get("g", (2 * v, b * c)))
            gx3, gy3 = g[:v].view(v, b, c), g[v:].view(v, b, c)
        for s in range(0, v, step):
            e = min(v, s + step)
            n = (e - s) * b
            if tiled_grad:  # the gradient rows of this tile only: stays in cache, no (2V, b*C) buffer
                gt = ops.tile_gradient_into(s, e, xd, ws.get("g_tile", (2 * (e - s), b * c)))
                gx_t, gy_t = gt[: e - s].view(n, c), gt[e - s:].view(n, c)
            else:
                gx_t, gy_t = gx3[s:e].view(n, c), gy3[s:e].view(n, c)
            self._pointwise_infer(x[s:e].view(n, c), xd3[s:e].view(n, c), gx_t, gy_t, out[s:e].view(n, c), ws, wts)
        return out

    def forward_separable_infer(self, hv: torch.Tensor, hf: torch.Tensor, pre: dict[str, Any], ws: _Workspace,
                                out: torch.Tensor) -> torch.Tensor:
        """Inference version of :meth:`forward_separable`; everything per vertex tile, nothing (V, b, C) but out."""
        v, c = hv.shape
        b = hf.shape[0]
        wts = self._infer_weights()
        hfw = pre["w1a"](hf)  # (b, H1)
        step = self._tile_step(b)
        hf3 = hf[None, :, :]
        for s in range(0, v, step):
            e = min(v, s + step)
            nv, n = e - s, (e - s) * b
            x_t = ws.get("sep_x", (nv, b, c))
            torch.add(hv[s:e, None, :], hf3, out=x_t)
            xd_t = ws.get("sep_xd", (nv, b, c))
            torch.addcmul(pre["xd"][s:e, None, :], pre["d"][s:e, None, :], hf3, out=xd_t)
            gx_t = ws.get("sep_gx", (nv, b, c))
            torch.addcmul(pre["gxv"][s:e, None, :], pre["gxd"][s:e, None, :], hf3, out=gx_t)
            gy_t = ws.get("sep_gy", (nv, b, c))
            torch.addcmul(pre["gyv"][s:e, None, :], pre["gyd"][s:e, None, :], hf3, out=gy_t)
            self._pointwise_infer(x_t.view(n, c), xd_t.view(n, c), gx_t.view(n, c), gy_t.view(n, c),
                                  out[s:e].view(n, c), ws, wts, h_init=(pre["h1v"][s:e], hfw))
        return out

    # -- autograd path ---------------------------------------------------------------------------

    def forward(self, x: torch.Tensor, ops: TorchOperators, trace: dict[str, list[torch.Tensor]] | None = None,
                prefix: str = "") -> torch.Tensor:
        """x (V, b, C) -> (V, b, C)."""
        v, b, c = x.shape
        x_dif = self.diffusion(x, ops)
        g = _StackedGradient.apply(x_dif.reshape(v, b * c), ops).view(2, v, b, c)  # one sparse product
        return self._finish(x, x_dif, g[0], g[1], None, trace, prefix)

    def forward_separable(self, hv: torch.Tensor, hf: torch.Tensor, ops: TorchOperators,
                          pre: dict[str, Any], trace: dict[str, list[torch.Tensor]] | None = None,
                          prefix: str = "") -> torch.Tensor:
        """The block on x[v, j] = hv[v] + hf[j] (hv (V, C), hf (b, C)), exploiting linearity.

        diffuse(hv + hf) = diffuse(hv) + D * hf with D = diffuse(1) (V, C) per channel, and the
        gradients likewise, so no spectral GEMM or sparse product runs per frame. ``pre`` holds the
        per-call constants from :meth:`separable_constants`.
        """
        x = hv[:, None, :] + hf[None, :, :]
        x_dif = torch.addcmul(pre["xd"][:, None, :], pre["d"][:, None, :], hf[None, :, :])
        gx = torch.addcmul(pre["gxv"][:, None, :], pre["gxd"][:, None, :], hf[None, :, :])
        gy = torch.addcmul(pre["gyv"][:, None, :], pre["gyd"][:, None, :], hf[None, :, :])
        h_init = pre["h1v"][:, None, :] + pre["w1a"](hf)[None, :, :]
        return self._finish(x, x_dif, gx, gy, h_init, trace, prefix)

    def separable_constants(self, hv: torch.Tensor, ops: TorchOperators) -> dict[str, Any]:
        """Per-call constants of :meth:`forward_separable` (independent of the frames)."""
        v, c = hv.shape
        ones = torch.ones(v, 1, device=hv.device, dtype=hv.dtype)
        coefs = heat_coefficients(ops.evals, self.diffusion.times())  # (k, C)
        spec_v = (ops.evecs_t_mass @ hv) * coefs
        spec_1 = (ops.evecs_t_mass @ ones) * coefs  # (k, C)
        both = ops.evecs @ torch.cat([spec_v, spec_1], 1)  # (V, 2C): [diffuse(hv) | D]
        g = _StackedGradient.apply(both, ops)  # (2V, 2C)
        first = [m for m in self.mlp.children() if isinstance(m, nn.Linear)][0]
        w1a = first.weight[:, :c]
        return {
            "xd": both[:, :c], "d": both[:, c:],
            "gxv": g[:v, :c], "gxd": g[:v, c:], "gyv": g[v:, :c], "gyd": g[v:, c:],
            "h1v": torch.addmm(first.bias, hv, w1a.t()),
            "w1a": lambda f: f @ w1a.t(),
        }

    def _finish(self, x: torch.Tensor, x_dif: torch.Tensor, gx: torch.Tensor, gy: torch.Tensor,
                h_init: torch.Tensor | None, trace: dict[str, list[torch.Tensor]] | None, prefix: str) -> torch.Tensor:
        """Per-vertex part on (V, b, C) tensors (autograd-friendly)."""
        v, b, c = x.shape
        n = v * b
        cw = self.gradient_features.complex_weights()
        out, gf = self._pointwise(x.reshape(n, c), x_dif.reshape(n, c), gx.reshape(n, c), gy.reshape(n, c), cw,
                                  None if h_init is None else h_init.reshape(n, -1))
        out = out.view(v, b, c)
        if trace is not None:
            trace.setdefault(prefix + "x_diffuse", []).append(x_dif.detach().clone())
            trace.setdefault(prefix + "x_grad", []).append(torch.stack([gx, gy], -1).detach())
            trace.setdefault(prefix + "grad_features", []).append(gf.detach().view(v, b, c).clone())
            trace.setdefault(prefix + "out", []).append(out.detach())
        return out


class DiffusionNet(nn.Module):
    """DiffusionNet (spectral diffusion, gradient features with rotations, outputs at vertices).

    Args:
        c_in: input channels; c_out: output channels.
        width: block width C; n_block: number of blocks; mlp_hidden: hidden sizes of each block's MLP.
        dropout: dropout (p = 0.5) inside the MLPs, as in the reference.
        frame_chunk: how many batch elements (frames) are folded into the channels at once.
        checkpoint_chunks: recompute each chunk in backward (activation checkpointing) so that
            training keeps the activations of one chunk only.
    """

    def __init__(
        self,
        c_in: int,
        c_out: int,
        width: int = 32,
        n_block: int = 4,
        mlp_hidden: Sequence[int] = (32, 32),
        dropout: bool = False,
        *,
        frame_chunk: int = 16,
        checkpoint_chunks: bool = False,
    ) -> None:
        super().__init__()
        if min(c_in, c_out, width, n_block) < 1 or any(h < 1 for h in mlp_hidden):
            raise ConfigError(
                f"DiffusionNet sizes must be positive: c_in={c_in} c_out={c_out} width={width} "
                f"n_block={n_block} mlp_hidden={tuple(mlp_hidden)}"
            )
        if frame_chunk < 1:
            raise ConfigError(f"frame_chunk must be >= 1, got {frame_chunk}")
        self.c_in, self.c_out, self.width, self.n_block = c_in, c_out, width, n_block
        self.mlp_hidden = tuple(int(h) for h in mlp_hidden)
        self.frame_chunk = int(frame_chunk)
        self.checkpoint_chunks = bool(checkpoint_chunks)
        self.first_lin = nn.Linear(c_in, width)
        self.last_lin = nn.Linear(width, c_out)
        for i in range(n_block):
            self.add_module(f"block_{i}", DiffusionNetBlock(width, self.mlp_hidden, dropout))

    @property
    def blocks(self) -> list[DiffusionNetBlock]:
        """The residual blocks, in order."""
        return [getattr(self, f"block_{i}") for i in range(self.n_block)]

    # -- checks ----------------------------------------------------------------------------------

    def _check_ops(self, ops: TorchOperators, v: int, ref: torch.Tensor) -> None:
        if not isinstance(ops, TorchOperators):
            raise OperatorError(f"expected TorchOperators, got {type(ops).__name__} (use TorchOperators.from_surface)")
        if ops.num_vertices != v:
            raise MeshError(f"the input has {v} vertices but the operators were computed for {ops.num_vertices}")
        if ops.dtype != ref.dtype or ops.device != ref.device:
            raise OperatorError(
                f"operators are {ops.dtype} on {ops.device} but the input is {ref.dtype} on {ref.device}: "
                "use ops.to(device, dtype)"
            )

    # -- core ------------------------------------------------------------------------------------

    def _fast_path(self, trace: Any) -> bool:
        """Whether the allocation-free inference path applies (no autograd, no trace, no active dropout)."""
        if torch.is_grad_enabled() or trace is not None:
            return False
        return not (self.training and any(isinstance(m, nn.Dropout) for m in self.modules()))

    def _chunk(self, first: Any, ops: TorchOperators, trace: dict[str, list[torch.Tensor]] | None) -> torch.Tensor:
        """``first(trace)`` -> activations after block 0 (V, b, W); remaining blocks + last_lin -> (b, V, C_out)."""
        h = first(trace)
        for i, block in enumerate(self.blocks[1:], start=1):
            h = block(h, ops, trace, f"block{i}_")
        return self.last_lin(h).transpose(0, 1)

    def _chunk_infer(self, first_infer: Any, b: int, ops: TorchOperators, ws: _Workspace) -> torch.Tensor:
        shape = (ops.num_vertices, b, self.width)
        h = first_infer(ws, ws.get("act0", shape))
        for i, block in enumerate(self.blocks[1:], start=1):
            h = block.forward_infer(h, ops, ws, ws.get(f"act{i % 2}", shape))
        return self.last_lin(h).transpose(0, 1)

    def _run_chunks(self, first_for: Any, first_infer_for: Any, batch: int, ops: TorchOperators,
                    trace: dict[str, list[torch.Tensor]] | None, frame_chunk: int | None) -> torch.Tensor:
        chunk = int(frame_chunk or self.frame_chunk)
        if chunk < 1:
            raise ConfigError(f"frame_chunk must be >= 1, got {chunk}")
        outs = []
        if self._fast_path(trace):
            ws = _Workspace(ops.device, ops.dtype)
            for s in range(0, batch, chunk):
                e = min(batch, s + chunk)
                outs.append(self._chunk_infer(first_infer_for(s, e), e - s, ops, ws))
        else:
            use_ckpt = self.checkpoint_chunks and torch.is_grad_enabled() and trace is None
            for s in range(0, batch, chunk):
                e = min(batch, s + chunk)
                if use_ckpt:
                    outs.append(_activation_checkpoint(
                        lambda s_=s, e_=e: self._chunk(first_for(s_, e_), ops, None), use_reentrant=False))
                else:
                    outs.append(self._chunk(first_for(s, e), ops, trace))
        return outs[0] if len(outs) == 1 else torch.cat(outs, 0)

    def forward(
        self,
        x: torch.Tensor,
        ops: TorchOperators,
        *,
        frame_chunk: int | None = None,
        trace: dict[str, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Per-vertex features x (B, V, C_in) or (V, C_in) -> (B, V, C_out) (or (V, C_out)).

        ``trace``, if a dict is given, receives the intermediates ``first_lin_out``,
        ``block{i}_x_diffuse``, ``block{i}_x_grad`` (..., 2: gx, gy), ``block{i}_grad_features`` and
        ``block{i}_out``, each (B, V, ...), for debugging and parity tests.
        """
        squeeze = x.dim() == 2
        if squeeze:
            x = x.unsqueeze(0)
        if x.dim() != 3 or x.shape[-1] != self.c_in:
            raise ConfigError(f"DiffusionNet expects input (B, V, {self.c_in}), got {tuple(x.shape)}")
        self._check_ops(ops, x.shape[1], x)
        lists: dict[str, list[torch.Tensor]] | None = {} if trace is not None else None
        block0 = self.blocks[0]

        def first_for(s: int, e: int) -> Any:
            def first(tr: dict[str, list[torch.Tensor]] | None) -> torch.Tensor:
                h = self.first_lin(x[s:e].transpose(0, 1))  # (V, b, W)
                if tr is not None:
                    tr.setdefault("first_lin_out", []).append(h.detach())
                return block0(h, ops, tr, "block0_")
            return first

        def first_infer_for(s: int, e: int) -> Any:
            def first(ws: _Workspace, out: torch.Tensor) -> torch.Tensor:
                h = self.first_lin(x[s:e].transpose(0, 1))  # (V, b, W)
                return block0.forward_infer(h, ops, ws, out)
            return first

        y = self._run_chunks(first_for, first_infer_for, x.shape[0], ops, lists, frame_chunk)
        if trace is not None and lists is not None:
            trace.update(_collect(lists))
        return y[0] if squeeze else y

    def forward_broadcast(
        self,
        per_vertex: torch.Tensor,
        per_frame: torch.Tensor,
        ops: TorchOperators,
        *,
        frame_chunk: int | None = None,
        trace: dict[str, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """The network on X[b, v] = concat(per_vertex[v], per_frame[b]) without building X.

        Args:
            per_vertex: (V, Cv) features shared by all frames (ScanTalk: the geometry descriptor).
            per_frame: (B, Cf) features shared by all vertices (ScanTalk: the audio latent); Cv + Cf = C_in.
        Returns:
            (B, V, C_out), equal to ``forward(concat(...))`` up to float rounding: first_lin is split by
            input columns, and block 0 uses the linearity of diffusion and gradients in its input
            (hv[v] + hf[b]) so that it needs no per-frame GEMM with the eigenbasis nor sparse product.
        """
        if per_vertex.dim() != 2 or per_frame.dim() != 2 or per_vertex.shape[1] + per_frame.shape[1] != self.c_in:
            raise ConfigError(
                f"forward_broadcast expects (V, Cv) and (B, Cf) with Cv + Cf = {self.c_in}, got "
                f"{tuple(per_vertex.shape)} and {tuple(per_frame.shape)}"
            )
        self._check_ops(ops, per_vertex.shape[0], per_vertex)
        cv = per_vertex.shape[1]
        w = self.first_lin.weight
        hv = F.linear(per_vertex, w[:, :cv], self.first_lin.bias)  # (V, W)
        hf = F.linear(per_frame, w[:, cv:])  # (B, W)
        block0 = self.blocks[0]
        pre = block0.separable_constants(hv, ops)
        lists: dict[str, list[torch.Tensor]] | None = {} if trace is not None else None

        def first_for(s: int, e: int) -> Any:
            def first(tr: dict[str, list[torch.Tensor]] | None) -> torch.Tensor:
                if tr is not None:
                    tr.setdefault("first_lin_out", []).append((hv[:, None, :] + hf[None, s:e, :]).detach())
                return block0.forward_separable(hv, hf[s:e], ops, pre, tr, "block0_")
            return first

        def first_infer_for(s: int, e: int) -> Any:
            def first(ws: _Workspace, out: torch.Tensor) -> torch.Tensor:
                return block0.forward_separable_infer(hv, hf[s:e], pre, ws, out)
            return first

        y = self._run_chunks(first_for, first_infer_for, per_frame.shape[0], ops, lists, frame_chunk)
        if trace is not None and lists is not None:
            trace.update(_collect(lists))
        return y

    def flops_per_item(self, num_vertices: int, nnz_grad: int, k_eig: int) -> int:
        """Floating-point operations (2 per multiply-add) of one batch element (frame) through the network.

        Counts the GEMMs and sparse products of the plain per-frame evaluation (:meth:`forward`):
        the eigenbasis projection and reconstruction, grad_x and grad_y, A_re/A_im, the MLPs, first
        and last linear. Element-wise work (exp, tanh, ReLU, additions) is not counted.

        Args:
            num_vertices: V; nnz_grad: non-zeros of grad_x (= of grad_y); k_eig: k.
        """
        v, c = num_vertices, self.width
        sizes = [3 * c, *self.mlp_hidden, c]
        per_block = (
            2 * v * k_eig * c * 2  # projection + reconstruction GEMMs
            + 2 * nnz_grad * c * 2  # grad_x, grad_y sparse products
            + 4 * v * c * c * 2  # A_re, A_im on gx, gy
            + sum(a * b for a, b in zip(sizes[:-1], sizes[1:])) * v * 2
        )
        return int(self.n_block * per_block + v * (self.c_in * c + c * self.c_out) * 2)


def _collect(lists: dict[str, list[torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Chunked trace lists of (V, b, ...) tensors -> (B, V, ...) tensors."""
    return {key: torch.cat([p.transpose(0, 1) for p in parts], 0) for key, parts in lists.items()}
