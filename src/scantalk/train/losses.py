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
* :func:`lip_gap_loss` -- against regression to the mean: the vertical gap between the
  upper- and lower-lip vertex sets (split at the lips' mean height on the neutral face),
  its MSE over frames plus the squared difference of its standard deviation over time
  (an output that hardly moves pays for every millimetre of missing amplitude).
* :func:`stillness_loss` -- the MSE of the predicted displacement on the vertices that the
  ground truth keeps still in this window (upper head, neck, open-mesh borders), plus, when
  ``still_peak > 0``, the mean peak squared displacement of the worst ``still_peak`` share of
  them (a mean over thousands of still vertices hardly sees a few drifting border vertices).

:func:`scantalk_loss` combines them with the weights of :class:`LossWeights`:
``total = mse * L_mse + lip * L_lip + velocity * L_vel + lip_gap * L_gap + still * L_still``.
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
    "lip_gap_loss",
    "split_lips",
    "stillness_loss",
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
        lip_gap: weight of the lip-gap term (:func:`lip_gap_loss`; needs the lip mask and
            the neutral face; 0 = off).
        still: weight of the stillness term (:func:`stillness_loss`; needs the neutral face;
            0 = off).
        still_threshold: a vertex counts as still when its ground-truth displacement stays
            below this in the whole window (metres).
        still_peak: share (0..1) of the still vertices, those with the largest peak predicted
            displacement over the window, whose mean peak squared displacement is added to the
            stillness term (0 = off).
    """

    mse: float = 1.0
    lip: float = 0.0
    velocity: float = 0.0
    lip_gap: float = 0.0
    still: float = 0.0
    still_threshold: float = 1e-4
    still_peak: float = 0.0

    def __post_init__(self) -> None:
        for name in ("mse", "lip", "velocity", "lip_gap", "still", "still_threshold", "still_peak"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not value >= 0.0:
                raise ConfigError(f"loss weight {name!r} must be a number >= 0, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.still_peak > 1.0:
            raise ConfigError(f"loss weight 'still_peak' is a share of the still vertices (0..1), got {self.still_peak!r}")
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


def split_lips(template: torch.Tensor, lip_idx: torch.Tensor, up: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """Upper and lower lip vertex ids: the lip vertices above / below their mean height.

    Args:
        template: (V, 3) neutral face, metres, ``up`` the vertical axis (VOCA frame: y).
        lip_idx: (L,) lip vertex ids (L >= 2).

    Returns:
        ``(upper_idx, lower_idx)``, each non-empty unless every lip vertex has the same height.
    """
    lip_idx = torch.as_tensor(lip_idx, dtype=torch.long, device=template.device)
    y = template.index_select(0, lip_idx)[:, up]
    mid = y.mean()
    return lip_idx[y > mid], lip_idx[y <= mid]


def lip_gap_loss(pred: torch.Tensor, target: torch.Tensor, upper_idx: torch.Tensor, lower_idx: torch.Tensor,
                 up: int = 1) -> torch.Tensor:
    """MSE of the lip gap over frames + squared difference of its standard deviation over time.

    The gap of a frame is the mean height of the upper-lip vertices minus that of the lower-lip
    vertices (metres). Sequences of one frame have no spread: only the MSE counts then.

    Args:
        pred, target: (T, V, 3) or (B, T, V, 3), metres.
        upper_idx, lower_idx: non-empty vertex id sets (see :func:`split_lips`).

    Returns:
        A scalar tensor in m^2.
    """
    _check_pair(pred, target)
    if upper_idx.numel() == 0 or lower_idx.numel() == 0:
        raise ValueError("lip_gap_loss needs non-empty upper and lower lip vertex sets")

    def gap(x: torch.Tensor) -> torch.Tensor:
        return x.index_select(-2, upper_idx)[..., up].mean(-1) - x.index_select(-2, lower_idx)[..., up].mean(-1)

    gp, gg = gap(pred), gap(target)
    loss = torch.mean((gp - gg) ** 2)
    if gp.shape[-1] >= 2:
        loss = loss + torch.mean((gp.std(dim=-1) - gg.std(dim=-1)) ** 2)
    return loss


def stillness_loss(pred: torch.Tensor, target: torch.Tensor, template: torch.Tensor, threshold: float,
                   peak: float = 0.0) -> torch.Tensor:
    """MSE of the predicted displacement on the vertices the ground truth keeps still (+ their worst peaks).

    A vertex is still when its ground-truth displacement from ``template`` stays below
    ``threshold`` (metres) in every frame of the window. Returns 0 (with a zero gradient) when
    no vertex is still.

    Args:
        pred, target: (T, V, 3), metres (absolute positions).
        template: (V, 3) neutral face, metres.
        threshold: metres.
        peak: share (0..1) of the still vertices with the largest peak squared displacement over
            the frames whose mean peak is added (0 = only the MSE).

    Returns:
        A scalar tensor in m^2.
    """
    _check_pair(pred, target)
    gt_motion = torch.linalg.vector_norm(target - template, dim=-1).amax(dim=-2)  # (V,) or (B, V)
    still = gt_motion < threshold
    if not bool(still.any()):
        return (pred * 0.0).sum()
    disp = pred - template
    w = still.to(pred.dtype).unsqueeze(-2).unsqueeze(-1)  # broadcast over frames and coordinates
    loss = (disp**2 * w).sum() / (w.sum() * pred.shape[-3] * 3)
    if peak > 0.0:
        peaks = (disp**2).sum(-1).amax(dim=-2)[still]  # (S,) worst frame of each still vertex, m^2
        k = max(1, int(round(peak * peaks.numel())))
        loss = loss + torch.topk(peaks, k).values.mean()
    return loss


def scantalk_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    weights: LossWeights,
    lip_idx: torch.Tensor | None = None,
    template: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The weighted sum of the enabled loss terms.

    Args:
        pred, target: (T, V, 3) or (B, T, V, 3), metres.
        weights: the loss weights; a term with weight 0 is not computed.
        lip_idx: (L,) lip vertex indices; required when ``weights.lip > 0`` or ``weights.lip_gap > 0``.
        template: (V, 3) neutral face; required when ``weights.lip_gap > 0`` or ``weights.still > 0``.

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
    if (weights.lip_gap > 0.0 or weights.still > 0.0) and template is None:
        raise ConfigError("loss.lip_gap / loss.still need the neutral face (template) of the sequence")
    if weights.lip_gap > 0.0:
        if lip_idx is None:
            raise ConfigError("the lip-gap loss is enabled (loss.lip_gap > 0) but no lip mask is known for this topology")
        upper, lower = split_lips(template, lip_idx)
        if upper.numel() and lower.numel():
            term = lip_gap_loss(pred, target, upper, lower)
            total = total + weights.lip_gap * term
            parts["lip_gap"] = float(term.detach())
    if weights.still > 0.0:
        term = stillness_loss(pred, target, template, weights.still_threshold, weights.still_peak)
        total = total + weights.still * term
        parts["still"] = float(term.detach())
    parts["loss"] = float(total.detach())
    return total, parts
