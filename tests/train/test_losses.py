"""Losses: MSE (paper Eq. 7), lip-masked MSE, velocity along TIME."""

from __future__ import annotations

import pytest
import torch

from scantalk.errors import ConfigError
from scantalk.train.losses import (
    LossWeights,
    lip_mse_loss,
    mse_loss,
    scantalk_loss,
    velocity_loss,
)


def _pair(T: int = 5, V: int = 7, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(T, V, 3, generator=g), torch.randn(T, V, 3, generator=g)


def test_mse_is_the_plain_mean_over_frames_vertices_and_coordinates() -> None:
    p, g = _pair()
    expected = sum(float(((p[t, v] - g[t, v]) ** 2).sum()) for t in range(5) for v in range(7)) / (5 * 7 * 3)
    assert float(mse_loss(p, g)) == pytest.approx(expected, rel=1e-6)


def test_lip_mse_only_sees_lip_vertices() -> None:
    p, g = _pair()
    lip = torch.tensor([1, 4])
    q = p.clone()
    q[:, [0, 2, 3, 5, 6]] += 10.0  # change non-lip vertices only
    assert float(lip_mse_loss(q, g, lip)) == pytest.approx(float(lip_mse_loss(p, g, lip)))
    expected = float(((p[:, [1, 4]] - g[:, [1, 4]]) ** 2).mean())
    assert float(lip_mse_loss(p, g, lip)) == pytest.approx(expected, rel=1e-6)
    with pytest.raises(ValueError):
        lip_mse_loss(p, g, torch.tensor([7]))


def test_velocity_differences_along_time_not_vertices() -> None:
    p, g = _pair()
    # a constant offset in time has zero velocity error ...
    assert float(velocity_loss(g + 0.3, g)) == pytest.approx(0.0, abs=1e-12)
    # ... but a per-vertex constant offset (same in every frame) also has zero TIME velocity,
    # which a vertex-axis difference (the published code) would not give:
    offset = torch.randn(1, 7, 3)
    assert float(velocity_loss(g + offset, g)) == pytest.approx(0.0, abs=1e-10)
    dp, dg = p[1:] - p[:-1], g[1:] - g[:-1]
    assert float(velocity_loss(p, g)) == pytest.approx(float(((dp - dg) ** 2).mean()), rel=1e-6)
    # a time-varying error is penalised
    ramp = torch.arange(5.0).view(5, 1, 1) * 0.1
    assert float(velocity_loss(g + ramp, g)) == pytest.approx(0.01, rel=1e-5)


def test_velocity_of_one_frame_is_zero_and_differentiable() -> None:
    p = torch.randn(1, 4, 3, requires_grad=True)
    loss = velocity_loss(p, torch.zeros(1, 4, 3))
    loss.backward()
    assert float(loss.detach()) == 0.0 and torch.all(p.grad == 0)


def test_weighted_sum_and_parts() -> None:
    p, g = _pair()
    lip = torch.tensor([0, 3])
    w = LossWeights(mse=1.0, lip=2.0, velocity=0.5)
    total, parts = scantalk_loss(p, g, w, lip)
    expected = mse_loss(p, g) + 2.0 * lip_mse_loss(p, g, lip) + 0.5 * velocity_loss(p, g)
    assert float(total) == pytest.approx(float(expected), rel=1e-6)
    assert set(parts) == {"mse", "lip", "velocity", "loss"}
    total2, parts2 = scantalk_loss(p, g, LossWeights())
    assert set(parts2) == {"mse", "loss"} and float(total2) == pytest.approx(float(mse_loss(p, g)))


def test_lip_weight_without_mask_is_a_config_error() -> None:
    p, g = _pair()
    with pytest.raises(ConfigError, match="lip"):
        scantalk_loss(p, g, LossWeights(lip=1.0), None)


@pytest.mark.parametrize("kwargs", [{"mse": -1.0}, {"mse": 0.0, "lip": 0.0, "velocity": 0.0}, {"velocity": "x"}])
def test_bad_weights_are_rejected(kwargs: dict) -> None:
    with pytest.raises(ConfigError):
        LossWeights(**kwargs)


def test_gradients_flow_through_all_terms() -> None:
    p, g = _pair()
    p.requires_grad_(True)
    total, _ = scantalk_loss(p, g, LossWeights(1.0, 1.0, 1.0), torch.tensor([2]))
    total.backward()
    assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0


def test_lip_gap_loss_sees_the_gap_and_its_spread() -> None:
    from scantalk.train.losses import lip_gap_loss, split_lips

    template = torch.zeros(4, 3)
    template[:2, 1] = 0.005  # upper lip
    template[2:, 1] = -0.005  # lower lip
    upper, lower = split_lips(template, torch.arange(4))
    assert upper.tolist() == [0, 1] and lower.tolist() == [2, 3]
    T = 20
    opening = 0.004 * torch.sin(torch.linspace(0, 6.28, T)).clamp(min=0)
    target = template.expand(T, 4, 3).clone()
    target[:, 2:, 1] -= opening[:, None]
    still = template.expand(T, 4, 3).clone()
    # a still mouth pays for the mean gap error AND for the missing spread
    gaps_missing = float(((opening - 0) ** 2).mean() + opening.std() ** 2)
    assert float(lip_gap_loss(still, target, upper, lower)) == pytest.approx(gaps_missing, rel=1e-5)
    assert float(lip_gap_loss(target, target, upper, lower)) == pytest.approx(0.0, abs=1e-14)
    # moving the whole face rigidly does not change the gap
    assert float(lip_gap_loss(target + 0.01, target, upper, lower)) == pytest.approx(0.0, abs=1e-12)


def test_stillness_loss_only_counts_vertices_the_ground_truth_keeps_still() -> None:
    from scantalk.train.losses import stillness_loss

    template = torch.zeros(3, 3)
    target = template.expand(5, 3, 3).clone()
    target[:, 0, 1] = 0.01  # vertex 0 moves in the ground truth
    pred = target.clone()
    pred[:, 0, 1] += 0.5  # error on the moving vertex: not a stillness error
    assert float(stillness_loss(pred, target, template, 1e-4)) == 0.0
    pred[:, 2, 0] = 0.003  # vertex 2 drifts although the truth keeps it still
    assert float(stillness_loss(pred, target, template, 1e-4)) == pytest.approx(0.003**2 / 6, rel=1e-5)


def test_stillness_peak_term_sees_a_few_drifting_border_vertices() -> None:
    from scantalk.train.losses import LossWeights, stillness_loss

    template = torch.zeros(200, 3)
    target = template.expand(4, 200, 3).clone()
    pred = target.clone()
    pred[2, :2, 1] = 0.004  # two of 200 still vertices (a border) jump by 4 mm in one frame
    mean_only = float(stillness_loss(pred, target, template, 1e-4))
    with_peak = float(stillness_loss(pred, target, template, 1e-4, peak=0.01))
    assert mean_only == pytest.approx(2 * 0.004**2 / (200 * 4 * 3), rel=1e-5)  # diluted 1/1200
    assert with_peak - mean_only == pytest.approx(0.004**2, rel=1e-5)  # the worst 1 % = those two, undiluted
    with pytest.raises(Exception, match="still_peak"):
        LossWeights(still=1.0, still_peak=1.5)


def test_new_terms_need_the_template() -> None:
    p, g = _pair()
    with pytest.raises(ConfigError, match="template"):
        scantalk_loss(p, g, LossWeights(still=1.0), torch.tensor([0, 1]))
    total, parts = scantalk_loss(p, g, LossWeights(lip_gap=1.0, still=1.0), torch.tensor([0, 1, 2, 3]), torch.zeros(7, 3) + g[0])
    assert {"lip_gap", "still", "loss"} <= set(parts) and torch.isfinite(total)
