"""Training losses of ScanTalk: MSE (paper Eq. 7), lip-masked MSE and a velocity loss.

All losses compare a predicted sequence with the ground truth on the same topology:
``pred`` and ``target`` are (T, V, 3) float tensors (or (B, T, V, 3)), in metres. Because
the losses only look at differences, it does not matter whether displacements or absolute
vertex positions are passed, as long as both tensors are of the same kind.

* :func:`mse_loss` -- the paper's loss (Eq. 7) as the published code computes it: the plain
  mean of the squared error over frames, vertices and coordinates. (Eq. 7 writes the sum of
  squared L2 norms divided by (T-1)(V-1); that is 3 T V / ((T-1)(V-1)) times this value, a
  constant factor close to 3 that only rescales the learning rate.)
* :func:`lip_mse_loss` -- the same mean restricted to the lip vertices of the topology.
* :func:`velocity_loss` -- the MSE of the frame-to-frame differences along TIME,
  ``(v[t+1] - v[t])`` predicted versus ground truth. (The published code takes the
  differences along the vertex axis instead, which is not a velocity; we fix it.)

:func:`scantalk_loss` combines them with the weights of :class:`LossWeights`:
``total = mse * L_mse + lip * L_lip + velocity * L_vel``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from scantalk.errors import ConfigError

__all__ = [
    "LossWeights",
    "mse_loss",
    "lip_mse_loss",
    "velocity_loss",
    "scantalk_loss",
]


@dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms (dimensionless).

    Attributes:
        mse: weight of the MSE over all vertices (the paper's loss; 1.0).
        lip: weight of the MSE over the lip vertices only (0 = off). The lip term is an
            EXTRA weight: lip vertices count in both terms.
        velocity: weight of the velocity loss along time (0 = off).
    """

    mse: float = 1.0
    lip: float = 0.0
    velocity: float = 0.0

    def __post_init__(self) -> None:
        for name in ("mse", "lip", "velocity"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not value >= 0.0:
                raise ConfigError(f"loss weight {name!r} must be a number >= 0, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.mse == 0.0 and self.lip == 0.0 and self.velocity == 0.0:
            raise ConfigError("all loss weights are 0: set at least one of mse, lip, velocity > 0")


def _check_pair(pred: torch.Tensor, target: torch.Tensor) -> None:
    if pred.shape != target.shape:
        raise ValueError(f"prediction {tuple(pred.shape)} and ground truth {tuple(target.shape)} differ in shape")
    if pred.dim() < 3 or pred.shape[-1] != 3:
        raise ValueError(f"expected (..., T, V, 3) tensors, got {tuple(pred.shape)}")


def mse_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error over frames, vertices and coordinates (paper Eq. 7, published code).

    Args:
        pred, target: (T, V, 3) or (B, T, V, 3), metres.

    Returns:
        A scalar tensor in m^2.
    """
    _check_pair(pred, target)
    return torch.mean((pred - target) ** 2)


def lip_mse_loss(pred: torch.Tensor, target: torch.Tensor, lip_idx: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the lip vertices only.

    Args:
        pred, target: (T, V, 3) or (B, T, V, 3), metres.
        lip_idx: (L,) int64, 0-based indices of the lip vertices of this topology (L >= 1).

    Returns:
        A scalar tensor in m^2.
    """
    _check_pair(pred, target)
    lip_idx = torch.as_tensor(lip_idx, dtype=torch.long, device=pred.device)
    if lip_idx.numel() == 0:
        raise ValueError("lip_idx is empty: the lip-masked loss needs at least one lip vertex")
    num_vertices = pred.shape[-2]
    if int(lip_idx.min()) < 0 or int(lip_idx.max()) >= num_vertices:
        raise ValueError(f"lip_idx out of range for a mesh with {num_vertices} vertices")
    diff = pred.index_select(-2, lip_idx) - target.index_select(-2, lip_idx)
    return torch.mean(diff**2)


def velocity_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """MSE of the frame-to-frame motion: ``(p[t+1] - p[t])`` versus ``(g[t+1] - g[t])``.

    The differences are taken along TIME (axis -3). A sequence of one frame has no velocity:
    the loss is then 0 (with a gradient of 0), not NaN.

    Args:
        pred, target: (T, V, 3) or (B, T, V, 3), metres.

    Returns:
        A scalar tensor in (m / frame)^2.
    """
    _check_pair(pred, target)
    if pred.shape[-3] < 2:
        return (pred * 0.0).sum()
    dp = pred[..., 1:, :, :] - pred[..., :-1, :, :]
    dg = target[..., 1:, :, :] - target[..., :-1, :, :]
    return torch.mean((dp - dg) ** 2)


def scantalk_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    weights: LossWeights,
    lip_idx: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The weighted sum of the enabled loss terms.

    Args:
        pred, target: (T, V, 3) or (B, T, V, 3), metres.
        weights: the loss weights; a term with weight 0 is not computed.
        lip_idx: (L,) lip vertex indices; required when ``weights.lip > 0``.

    Returns:
        ``(total, parts)``: the scalar loss to back-propagate and a dict of the detached
        unweighted terms (``"mse"``, ``"lip"``, ``"velocity"``, as floats) plus ``"loss"``.

    Raises:
        ConfigError: the lip term is enabled but ``lip_idx`` is None.
    """
    parts: dict[str, float] = {}
    total = pred.new_zeros(())
    if weights.mse > 0.0:
        term = mse_loss(pred, target)
        total = total + weights.mse * term
        parts["mse"] = float(term.detach())
    if weights.lip > 0.0:
        if lip_idx is None:
            raise ConfigError(
                "the lip-masked loss is enabled (loss.lip > 0) but no lip mask is known for this "
                "topology: give the dataset a lip_mask file or set loss.lip = 0"
            )
        term = lip_mse_loss(pred, target, lip_idx)
        total = total + weights.lip * term
        parts["lip"] = float(term.detach())
    if weights.velocity > 0.0:
        term = velocity_loss(pred, target)
        total = total + weights.velocity * term
        parts["velocity"] = float(term.detach())
    parts["loss"] = float(total.detach())
    return total, parts
