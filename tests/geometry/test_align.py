"""Alignment into the model frame (metres, y up, +z front) and back."""

from __future__ import annotations

import numpy as np
import pytest

from scantalk.errors import MeshError
from scantalk.geometry.align import Alignment, estimate_alignment, rotation_from_up_forward
from scantalk.geometry.face import guess_units
from tests.support.meshes import icosphere


def _face_like() -> tuple[np.ndarray, np.ndarray]:
    """A half-sphere shell of radius 0.1 m facing +z, shifted to sit like a VOCA face."""
    v, f = icosphere(3, 0.1)
    keep = v[:, 2] > -0.02
    remap = -np.ones(len(v), dtype=np.int64)
    remap[keep] = np.arange(keep.sum())
    f = remap[f]
    f = f[(f >= 0).all(1)]
    v = v[keep] + np.array([0.0, 0.0, -0.02])
    return v, f


def test_mesh_already_in_model_frame_is_left_alone():
    v, f = _face_like()
    res = estimate_alignment(v, f, auto_orient=False)
    assert res.alignment.is_identity()
    assert res.units == "m" and res.confident


@pytest.mark.parametrize("unit,factor", [("mm", 1000.0), ("cm", 100.0)])
def test_units_are_guessed_and_converted(unit, factor):
    v, f = _face_like()
    res = estimate_alignment(v * factor + 5.0 * factor, f, auto_orient=False)
    assert res.units == unit
    assert res.alignment.scale == pytest.approx(1.0 / factor)
    model = res.alignment.to_model(v * factor + 5.0 * factor)
    assert model[:, 2].max() == pytest.approx(0.078, abs=1e-9)
    assert abs(0.5 * (model[:, 0].max() + model[:, 0].min())) < 1e-9


def test_explicit_axes_rotate_z_up_mesh_to_y_up():
    v, f = _face_like()
    # The same face with z up and looking -y.
    r = rotation_from_up_forward(np.array([0, 0, 1.0]), np.array([0, -1.0, 0]))
    user = v @ r  # inverse rotation: model -> user
    res = estimate_alignment(user, f, up="+z", forward="-y", recentre=False)
    np.testing.assert_allclose(res.alignment.to_model(user), v, atol=1e-12)


def test_suspicious_orientation_is_reported_and_auto_fixed():
    v, f = _face_like()
    r = rotation_from_up_forward(np.array([0, 1.0, 0]), np.array([1.0, 0, 0]))
    user = v @ r  # face now looks along +x
    res = estimate_alignment(user, f, auto_orient=False)
    assert not res.confident and any("mean normal" in w for w in res.warnings)
    fixed = estimate_alignment(user, f)  # not a face: the pose fit is unsure, the open mask is turned
    n = fixed.alignment.rotation @ np.array([1.0, 0, 0])
    assert n[2] > 0.95


def test_round_trip_points_and_displacements():
    al = Alignment(0.001, rotation_from_up_forward(np.array([0, 0, 1.0]), np.array([0, -1.0, 0])), [0.1, -0.2, 0.3])
    p = np.random.default_rng(0).normal(size=(50, 3)) * 100
    np.testing.assert_allclose(al.to_user(al.to_model(p)), p, atol=1e-9)
    d_model = np.random.default_rng(1).normal(size=(4, 50, 3)).astype(np.float32) * 1e-3
    moved_user = al.to_user(al.to_model(p)[None] + d_model)
    np.testing.assert_allclose(moved_user - p[None], al.displacement_to_user(d_model), atol=1e-6)
    back = Alignment.from_matrix(al.matrix())
    np.testing.assert_allclose(back.matrix(), al.matrix(), atol=1e-12)


def test_unknown_scale_is_rescaled_with_a_warning():
    v, f = _face_like()
    res = estimate_alignment(v * 37, f, auto_orient=False)  # 7.4 units wide: no unit fits
    assert not res.confident and res.warnings
    width = np.ptp(res.alignment.to_model(v * 37)[:, 0])
    assert width == pytest.approx(0.19, rel=1e-6)


def test_bad_transforms_are_rejected():
    with pytest.raises(MeshError, match="4x4"):
        Alignment.from_matrix(np.eye(3))
    shear = np.eye(4)
    shear[0, 1] = 0.5
    with pytest.raises(MeshError, match="similarity"):
        Alignment.from_matrix(shear)
    mirror = np.diag([-1.0, 1, 1, 1])
    with pytest.raises(MeshError, match="mirror"):
        Alignment.from_matrix(mirror)
    with pytest.raises(MeshError, match="axis"):
        estimate_alignment(np.eye(3), None, up="north")


def test_guess_units_one_rule():
    assert (guess_units(0.25).unit, guess_units(0.25).scale_to_metres) == ("m", 1.0)
    assert guess_units(0.6).unit == "m"  # a bust: inspect and animate agree (they disagreed before)
    assert guess_units(25.0).unit == "cm" and guess_units(25.0).scale_to_metres == 0.01
    assert guess_units(250.0).unit == "mm"
    assert guess_units(7.0).unit == "unknown" and guess_units(7.0).scale_to_metres is None
