"""Fixtures of the nn tests: the icosphere as the network sees it."""

from __future__ import annotations

import pytest
import torch

from scantalk.nn.diffusion_net import TorchOperators
from tests.support.models import sphere_ops, sphere_surface


@pytest.fixture(scope="module")
def torch_sphere() -> tuple[torch.Tensor, TorchOperators]:
    """(vertices (162, 3) float32, TorchOperators with k = 32) of a radius-0.1 icosphere."""
    v, _, _ = sphere_surface()
    return torch.from_numpy(v).float(), sphere_ops()


@pytest.fixture(scope="module")
def torch_sphere_k128() -> tuple[torch.Tensor, TorchOperators]:
    """The same with k = 128 eigenpairs: the published models' (not stored in their weights)."""
    v, _, _ = sphere_surface(2, 128)
    return torch.from_numpy(v).float(), sphere_ops(2, 128)
