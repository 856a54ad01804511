"""DiffusionNet as written by Sharp et al. (2022), one frame at a time: the readable reference.

Spectral diffusion with a learned time per channel, rotation-aware spatial-gradient features, a
per-vertex MLP and a residual connection in every block, a first and a last linear layer; the size
and shape of the original ``diffusion_net/layers.py`` (spectral method, gradient rotations on,
outputs at vertices). Parameter names are exactly the reference implementation's (``first_lin``,
``last_lin``, ``block_{i}.diffusion.diffusion_time``, ``block_{i}.gradient_features.A_re/A_im``,
``block_{i}.mlp.miniMLP_mlp_layer_00{0,1,2}``), so published weights load unchanged.

The network the model runs is :mod:`scantalk.nn.diffusion_net.fused` (the same function batched over
frames, with fused kernels); ``tests/nn/test_diffusion_net.py`` checks the two against each other.
Two deliberate differences from the original, shared by both: heat-kernel coefficients below 1e-20
are flushed to 0 (:data:`HEAT_COEF_CUTOFF`), and the clamp of the diffusion times is functional with
the in-place clamp's gradient (:class:`ClampMinProjected`).

Units: diffusion times in unit^2 of the mesh (metres in the VOCA frame).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from scantalk.nn.diffusion_net.operators import TorchOperators

__all__ = ["DIFFUSION_TIME_MIN", "HEAT_COEF_CUTOFF", "heat_coefficients", "ClampMinProjected", "MiniMLP",
           "LearnedTimeDiffusion", "SpatialGradientFeatures", "DiffusionNetBlock", "DiffusionNet"]

#: Lower bound of the learned diffusion times (unit^2), as in the reference.
DIFFUSION_TIME_MIN = 1e-8

#: heat-kernel coefficients below this are set to 0: they are invisible in float32 sums (eps 1.2e-7),
#: and left alone they become denormal numbers (exp(-lambda t) < 1.2e-38 for lambda t > 87, reached
#: on dense meshes), which slow every later GEMM by 3-5x (measured: 105 vs 30 ms per decoder frame
#: on a 10k-vertex mesh).
HEAT_COEF_CUTOFF = 1e-20


def heat_coefficients(evals: torch.Tensor, times: torch.Tensor) -> torch.Tensor:
    """(k, C) spectral heat-kernel coefficients exp(-evals[j] * times[c]), flushed to 0 below 1e-20."""
    c = torch.exp(-evals[:, None] * times[None, :])
    return torch.where(c < HEAT_COEF_CUTOFF, torch.zeros_like(c), c)


class ClampMinProjected(torch.autograd.Function):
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
        return ClampMinProjected.apply(self.diffusion_time, DIFFUSION_TIME_MIN)

    def forward(self, x: torch.Tensor, ops: TorchOperators) -> torch.Tensor:
        """x (V, ..., C) -> diffused, same shape: evecs (exp(-evals t) * (evecs^T (mass * x))).

        Any middle axes (frames) are folded into the GEMMs' columns: one (k, V) and one (V, k) product.
        """
        v, c = x.shape[0], x.shape[-1]
        coefs = heat_coefficients(ops.evals, self.times())  # (k, C)
        spec = (ops.evecs_t_mass @ x.reshape(v, -1)).view(-1, x[0].numel() // c, c)  # (k, b, C)
        spec = spec * coefs[:, None, :]
        return (ops.evecs @ spec.view(spec.shape[0], -1)).view(x.shape)


class SpatialGradientFeatures(nn.Module):
    """Rotation-aware gradient features tanh(gx * Re + gy * Im), Re + i Im = (A_re + i A_im)(gx + i gy)."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.width = width
        self.A_re = nn.Linear(width, width, bias=False)
        self.A_im = nn.Linear(width, width, bias=False)

    def forward(self, gx: torch.Tensor, gy: torch.Tensor) -> torch.Tensor:
        """gx, gy (N, C): real and imaginary part of the tangent gradient per channel -> (N, C)."""
        re = self.A_re(gx) - self.A_im(gy)
        im = self.A_re(gy) + self.A_im(gx)
        return torch.tanh(gx * re + gy * im)


class DiffusionNetBlock(nn.Module):
    """x + MLP([x, diffuse(x), gradient_features(grad diffuse(x))]) on one frame's (V, C) features."""

    def __init__(self, width: int, mlp_hidden: Sequence[int], dropout: bool = False) -> None:
        super().__init__()
        self.width = width
        self.diffusion = LearnedTimeDiffusion(width)
        self.gradient_features = SpatialGradientFeatures(width)
        self.mlp = MiniMLP([3 * width, *mlp_hidden, width], dropout=dropout)

    def forward(self, x: torch.Tensor, ops: TorchOperators) -> torch.Tensor:
        """x (V, C) -> (V, C)."""
        x_diffuse = self.diffusion(x, ops)
        gx = ops.grad_x @ x_diffuse  # sparse CSR (V, V) @ dense (V, C)
        gy = ops.grad_y @ x_diffuse
        features = self.gradient_features(gx, gy)
        return x + self.mlp(torch.cat([x, x_diffuse, features], dim=-1))


class DiffusionNet(nn.Module):
    """first_lin -> n_block residual blocks -> last_lin, on one frame's per-vertex features.

    Args:
        c_in: input channels; c_out: output channels.
        width: block width C; n_block: number of blocks; mlp_hidden: hidden sizes of each block's MLP.
        dropout: dropout (p = 0.5) inside the MLPs, as in the reference.
    """

    #: the residual block class (the fused network uses its own, with the same parameters)
    block_type: type[nn.Module] = DiffusionNetBlock

    def __init__(self, c_in: int, c_out: int, width: int = 32, n_block: int = 4,
                 mlp_hidden: Sequence[int] = (32, 32), dropout: bool = False) -> None:
        super().__init__()
        self.c_in, self.c_out, self.width, self.n_block = c_in, c_out, width, n_block
        self.mlp_hidden = tuple(int(h) for h in mlp_hidden)
        self.first_lin = nn.Linear(c_in, width)
        self.last_lin = nn.Linear(width, c_out)
        for i in range(n_block):
            self.add_module(f"block_{i}", self.block_type(width, self.mlp_hidden, dropout))

    @property
    def blocks(self) -> list[nn.Module]:
        """The residual blocks, in order."""
        return [getattr(self, f"block_{i}") for i in range(self.n_block)]

    def forward(self, x: torch.Tensor, ops: TorchOperators) -> torch.Tensor:
        """x (V, C_in) -> (V, C_out)."""
        h = self.first_lin(x)
        for block in self.blocks:
            h = block(h, ops)
        return self.last_lin(h)
