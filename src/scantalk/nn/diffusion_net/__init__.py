"""DiffusionNet with sparse operators (Sharp et al., 2022, as ScanTalk uses it).

* :mod:`~scantalk.nn.diffusion_net.operators` -- :class:`TorchOperators` (one mesh's operators as torch
  tensors) and the stacked sparse gradient product;
* :mod:`~scantalk.nn.diffusion_net.reference` -- the readable per-frame network, layer by layer as the
  original ``layers.py``;
* :mod:`~scantalk.nn.diffusion_net.fused` -- the same network batched over frames with fused kernels:
  the :class:`DiffusionNet` the model runs (same parameter names; checked against the reference).
"""

from __future__ import annotations

from scantalk.nn.diffusion_net.fused import DiffusionNet, DiffusionNetBlock
from scantalk.nn.diffusion_net.operators import TorchOperators
from scantalk.nn.diffusion_net.reference import (
    DIFFUSION_TIME_MIN,
    HEAT_COEF_CUTOFF,
    LearnedTimeDiffusion,
    MiniMLP,
    SpatialGradientFeatures,
    heat_coefficients,
)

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
