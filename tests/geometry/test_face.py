"""The face module: pose from geometry alone, landmarks, units, mouth (incl. a single-loop slit), reference asset."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from scantalk.data.synthetic.head import (
    procedural_head,
    reference_face_arrays,
    sculpted_bust,
)
from scantalk.geometry import Mesh
from scantalk.geometry.align import estimate_alignment
from scantalk.geometry.face import CONFIDENCE_THRESHOLD, estimate_pose, fit_landmarks
from scantalk.geometry.face.features import locate_mouth
from scantalk.geometry.face.pose import rotation_angle_deg
from scantalk.geometry.face.reference import reference_face
from scantalk.geometry.inspect import inspect_mesh
from scantalk.geometry.io import read_mesh
from scantalk.geometry.topology import boundary_loops
from tests.support.meshes import icosphere


def _pose(seed: int) -> tuple[np.ndarray, float, np.ndarray]:
    rng = np.random.default_rng(seed)
    return Rotation.random(random_state=seed).as_matrix(), float(10 ** rng.uniform(-1, 1)), rng.normal(size=3)


@pytest.mark.parametrize("case", [0, 1])
def test_pose_of_a_rotated_scaled_moved_head_is_recovered(case):
    head = procedural_head(seed=5 * case, resolution=2500, triangulation=("grid", "random")[case])
    r, k, t = _pose(case + 10)
    user = (k * 1000.0) * head.vertices @ r.T + t  # millimetres x an arbitrary factor
    fit = estimate_pose(user, head.faces)
    assert rotation_angle_deg(fit.rotation, r.T) < 5.0
    assert fit.scale == pytest.approx(1.0 / (1000.0 * k), rel=0.1)
    assert fit.confidence >= CONFIDENCE_THRESHOLD
    assert np.isfinite(fit.translation).all()


def test_a_sphere_is_not_a_confident_face_and_the_warning_names_the_flags():
    v, f = icosphere(3, 0.1)
    fit = estimate_pose(v, f)
    assert fit.confidence < CONFIDENCE_THRESHOLD
    res = estimate_alignment(v, f)
    assert not res.confident and res.method.startswith("axes")
    assert any("--up/--forward" in w and "--landmarks" in w and "--transform" in w for w in res.warnings)


def test_alignment_uses_the_fit_and_snaps_units_and_upright_rotations():
    head = procedural_head(seed=0, resolution=2500)  # sized like the reference: the unit is sure
    # z up, looking -y, millimetres: a common scanner export
    r = Rotation.from_euler("x", -90, degrees=True).as_matrix()
    user = 1000.0 * head.vertices @ r.T
    res = estimate_alignment(user, head.faces)
    assert res.confident and res.units == "mm" and res.alignment.scale == pytest.approx(0.001)
    np.testing.assert_allclose(res.alignment.rotation, r.T, atol=1e-9)  # snapped to the axis-aligned rotation
    upright = estimate_alignment(head.vertices, head.faces)
    assert upright.alignment.is_identity() and upright.units == "m"


def test_transform_and_landmarks_override_the_fit():
    head = procedural_head(seed=0, resolution=2500)
    m = np.diag([2.0, 2.0, 2.0, 1.0])
    assert estimate_alignment(head.vertices, head.faces, matrix=m).method == "transform"
    ref = reference_face()
    r, k, t = _pose(3)
    pts = (ref.landmarks - t) @ r / k  # user points that map onto the reference's landmarks
    s, rot, _, res = fit_landmarks(pts, ref.landmark_ids)
    assert res < 1e-9 and s == pytest.approx(k) and rotation_angle_deg(rot, r) < 1e-6
    lm68 = np.zeros((68, 3))
    lm68[ref.landmark_ids] = pts
    al = estimate_alignment(head.vertices, head.faces, landmarks=lm68[ref.landmark_ids],
                            landmark_ids=ref.landmark_ids)
    assert al.method == "landmarks" and rotation_angle_deg(al.alignment.rotation, r) < 1e-6


def test_a_bust_whose_only_boundary_loop_is_the_mouth_slit():
    bust = sculpted_bust(seed=1, resolution=3000)
    assert len(boundary_loops(bust.faces)) == 1
    mouth = locate_mouth(bust.vertices, bust.faces)
    assert mouth.method == "opening" and mouth.has_opening
    assert abs(mouth.centre[1] - (-0.045)) < 0.01
    r, _, t = _pose(4)
    info = inspect_mesh(Mesh(bust.vertices @ r.T * 100.0 + t, bust.faces), repair=False)  # cm, rotated
    assert info["mouth_opening"]["likely"] is True and "only boundary loop" in info["mouth_opening"]["reason"]
    assert info["pose"]["confident"] and info["pose"]["units"] == "cm"
    assert info["mouth"]["method"] == "opening"


def test_closed_lips_give_the_lip_line():
    head = procedural_head(seed=1, resolution=3000, mouth_opening=False)
    mouth = locate_mouth(head.vertices, head.faces)
    assert mouth.method == "lip-line" and abs(mouth.centre[1] + 0.045) < 0.006


def test_reference_asset_is_current():
    fresh = reference_face_arrays()
    ref = reference_face()
    for name in ("core_points", "core_normals", "profile", "landmarks", "nose_tip"):
        np.testing.assert_allclose(getattr(ref, name), fresh[name], atol=1e-9, err_msg=name)


def test_the_video_camera_frames_the_face_not_the_bounding_box():
    from scantalk.export.render import Renderer

    head = procedural_head(seed=0, resolution=1500)
    # a big block below the face (shoulders): the bounding box doubles, the face does not
    body = Mesh(*icosphere(2, 0.25))
    v = np.concatenate([head.vertices, body.vertices + np.array([0.0, -0.45, -0.05])])
    f = np.concatenate([head.faces, body.faces + len(head.vertices)])
    whole = Renderer(f, v, size=(64, 64))
    face = Renderer(f, v, size=(64, 64), focus=((0.0, -0.02, 0.03), 0.13))
    assert face.views[0].scale > 2.0 * whole.views[0].scale
    assert abs(face.views[0].center[1] + 0.02) < 0.05


@pytest.mark.parametrize("relative", [
    "data/meshes/flame/FLAME_sample.ply",
    "data/meshes/multiface_templates/20171024.ply",
    "data/meshes/multiface_templates/20180226.ply",
    "data/meshes/biwi6_templates/F1.obj",
])
def test_registered_faces_already_in_the_model_frame_are_left_upright(shared_file, relative):
    mesh = read_mesh(shared_file(relative))
    t = estimate_alignment(mesh.vertices, mesh.faces).to_dict()["transform"]
    np.testing.assert_allclose(np.asarray(t["rotation"]), np.eye(3), atol=1e-9)  # these two Multiface fit ~10 deg off
    assert t["scale"] == 1.0


@pytest.mark.parametrize("turn", [("z", 180), ("y", 180), ("x", 180)])
def test_an_upside_down_or_turned_round_head_recovers_its_pose(turn):
    # the symmetry plane leaves these half turns open: the fit must tell them apart, not pick one
    head = procedural_head(seed=4, resolution=2500, triangulation="random")
    r = Rotation.from_euler(turn[0], turn[1], degrees=True).as_matrix() @ Rotation.from_euler(
        "xyz", [7, -11, 5], degrees=True).as_matrix()
    user = 1000.0 * head.vertices @ r.T
    fit = estimate_pose(user, head.faces)
    assert rotation_angle_deg(fit.rotation, r.T) < 8.0
    assert fit.confidence >= CONFIDENCE_THRESHOLD


def test_a_featureless_symmetric_shape_is_not_a_confident_face():
    # an egg is mirror-symmetric and has a "profile", but nothing tells its front from its back:
    # the margin between its turned candidates is small and the fit must say it is unsure
    v, f = icosphere(3, 1.0)
    v = v * np.array([0.075, 0.11, 0.09]) * (1.0 + 0.25 * (v[:, 1:2] > 0))
    fit = estimate_pose(v, f)
    assert fit.confidence < CONFIDENCE_THRESHOLD
    assert not estimate_alignment(v, f).confident


def test_the_lip_contact_is_on_the_front_of_the_lips_not_inside_the_mouth():
    head = procedural_head(seed=0, resolution=4000)
    mouth = locate_mouth(head.vertices, head.faces)
    ref = reference_face()
    truth = 0.5 * (ref.landmark(62) + ref.landmark(66))  # the reference is this head (seed 0)
    assert np.linalg.norm(mouth.lip_contact - truth) < 0.004
    assert mouth.lip_contact[2] > head.vertices[mouth.loop, 2].mean() + 0.001  # in front of the opening rim


def test_a_fitted_scale_that_only_roughly_matches_a_unit_is_reported_as_a_guess():
    # a head 30 % larger than the reference face, in mm: the size says mm and the fit 24 % off it;
    # the same as a reference-sized head scaled by 1.3: the unit is used but reported as a guess
    head = procedural_head(seed=2, resolution=2500)
    odd = estimate_alignment(1000.0 * head.vertices, head.faces)
    assert odd.units == "mm" and odd.alignment.scale == pytest.approx(0.001) and not odd.confident
    assert any("--units" in w for w in odd.warnings)


@pytest.mark.parametrize("relative", ["data/meshes/flame/FLAME_sample.ply", "data/meshes/flame/FLAME_sample_remeshed.ply"])
def test_an_upright_flame_file_is_trusted_without_a_pose_warning(shared_file, relative):
    # the fit alone can be unsure on FLAME (about 70 % of the reference face within 6 mm); then it lands
    # within the snap angle of the file's own axes: either way the CLI must not tell the user to pass
    # --up/--forward
    mesh = read_mesh(shared_file(relative))
    res = estimate_alignment(mesh.vertices, mesh.faces)
    assert res.confident
    assert res.confidence >= CONFIDENCE_THRESHOLD or "agrees with the file's axes" in res.method
    assert not res.warnings
    np.testing.assert_allclose(res.alignment.rotation, np.eye(3), atol=1e-9)


def test_only_a_face_like_fit_near_the_files_axes_confirms_them():
    from scipy.spatial.transform import Rotation

    from scantalk.geometry.align import _confirms_file_axes
    from scantalk.geometry.face import PoseFit, guess_units

    metres = guess_units(np.array([[0.0, 0.0, 0.0], [0.2, 0.3, 0.2]]))
    assert metres.scale_to_metres is not None

    def fit(deg: float, inliers: float = 0.7, nose_mm: float = 30.0) -> PoseFit:
        r = Rotation.from_euler("x", deg, degrees=True).as_matrix()
        return PoseFit(1.0, r, np.zeros(3), 0.4, inliers, 1.0, 0.001, 0.01, "test",
                       details={"nose_prominence_mm": nose_mm})

    assert _confirms_file_axes(fit(8.0), metres)
    assert not _confirms_file_axes(fit(25.0), metres)  # too far from the file's axes
    assert not _confirms_file_axes(fit(2.0, inliers=0.5), metres)  # not enough of a face
    assert not _confirms_file_axes(fit(2.0, nose_mm=5.0), metres)  # no nose: a dome, an egg
    unknown = guess_units(np.array([[0.0, 0.0, 0.0], [3.0, 4.0, 3.0]]))  # 4 units: no m / cm / mm size
    assert unknown.scale_to_metres is None
    assert not _confirms_file_axes(fit(2.0), unknown)  # an arbitrarily scaled file has no trusted frame


@pytest.mark.parametrize("tilt_deg", [12.0, 18.0])
def test_a_mirror_plane_seeded_off_is_refined_to_the_true_one(tilt_deg):
    # the 200-direction grid is ~10 degrees apart and mirror ICP left planes 10-20 degrees off on some
    # meshes (FLAME_sample_remeshed): the profile was then matched on an oblique section
    from scipy.spatial import cKDTree

    from scantalk.geometry.face.pose import _refine_plane
    from scantalk.geometry.face.surface import sample_surface

    head = procedural_head(seed=0, resolution=2500)
    r = Rotation.random(random_state=3).as_matrix()
    pts, _ = sample_surface(head.vertices @ r.T, head.faces, 4000, seed=0)
    c0 = pts.mean(0)
    x = (pts - c0) / np.sqrt(np.mean(np.sum((pts - c0) ** 2, axis=1)))
    true_n = r @ np.array([1.0, 0.0, 0.0])
    seed_n = Rotation.from_rotvec(np.radians(tilt_deg) * r @ np.array([0.0, 0.6, 0.8])).apply(true_n)
    n, _ = _refine_plane(x, cKDTree(x), seed_n, float(np.median(x @ seed_n)))
    assert np.degrees(np.arccos(min(1.0, abs(float(n @ true_n))))) < 3.0


@pytest.mark.parametrize("upside_down", [False, True])
def test_the_turn_sweep_recovers_a_pose_the_profile_match_turned_wrong(upside_down):
    # a full Multiface head: the profile match's best hypotheses were all turned 20-160 degrees
    # about the mirror plane's normal, and the right pose was never refined; the sweep turns the
    # best on-plane hypothesis through the full circle, as it is and upside down
    from scipy.spatial import cKDTree

    from scantalk.geometry.face.pose import _sweep, _turn
    from scantalk.geometry.face.surface import sample_surface

    head = procedural_head(seed=2, resolution=2500)
    r = Rotation.random(random_state=4).as_matrix()
    pts, _ = sample_surface(head.vertices @ r.T, head.faces, 4000, seed=0)
    c0 = pts.mean(0)
    r0 = float(np.sqrt(np.mean(np.sum((pts - c0) ** 2, axis=1))))
    x = (pts - c0) / r0
    truth = r.T  # model = r.T @ user, so z = r0 * r.T @ x + r.T @ c0
    wrong = _turn("x", 90.0) @ (_turn("z", 180.0) if upside_down else np.eye(3)) @ truth
    base = (1.0, r0, wrong, truth @ c0, "test")
    swept = sorted(_sweep(x, cKDTree(x), base), key=lambda q: q[0])
    assert len(swept) == 23  # 12 turns x (as is, upside down), less the base itself
    assert rotation_angle_deg(base[2], truth) > 80.0
    assert rotation_angle_deg(swept[0][2], truth) < 10.0


def test_a_face_like_fit_at_zero_confidence_beats_axes_that_fit_clearly_worse():
    # full Multiface heads fit right with 54 % of the reference face within 6 mm, under the
    # confidence ramp: they were left in whatever axes they arrived in
    from scantalk.geometry.align import _fit_beats_axes
    from scantalk.geometry.face import PoseFit

    def fit(confidence: float = 0.0, inliers: float = 0.54, nose_mm: float = 37.0, gap_mm: float = 15.0) -> PoseFit:
        return PoseFit(1.0, np.eye(3), np.zeros(3), confidence, inliers, 1.0, 0.0, 0.01, "test",
                       details={"nose_prominence_mm": nose_mm, "upright_gap_mm": gap_mm})

    assert _fit_beats_axes(fit())
    assert _fit_beats_axes(fit(confidence=0.2, inliers=0.3, nose_mm=5.0))  # unsure but above zero
    assert not _fit_beats_axes(fit(gap_mm=0.2))  # the file's own axes fit about as well: keep them
    assert not _fit_beats_axes(fit(inliers=0.45))  # under half the reference face: not a face fit
    assert not _fit_beats_axes(fit(nose_mm=8.0))  # no nose standing out: a dome, the back of a head


def test_a_multiface_like_head_in_any_pose_is_rotated_by_a_zero_confidence_face_fit(monkeypatch):
    # the pipeline's decision, end to end: a face-like fit with zero confidence is used (reported
    # unsure) rather than the random axes the mesh arrived in
    import scantalk.geometry.align as align_mod
    from scantalk.geometry.face import PoseFit
    from scantalk.geometry.face import estimate_pose as real_estimate_pose

    head = procedural_head(seed=1, resolution=2500)
    r = Rotation.random(random_state=8).as_matrix()
    user = head.vertices @ r.T

    def zero_confidence(v, f=None, **kw):
        real = real_estimate_pose(v, f, **kw)
        details = {**real.details, "nose_prominence_mm": 30.0}
        return PoseFit(real.scale, real.rotation, real.translation, 0.0, 0.54, real.residual_mm, real.margin,
                       real.symmetry, real.method, details=details)

    monkeypatch.setattr(align_mod, "estimate_pose", zero_confidence)
    res = estimate_alignment(user, head.faces)
    assert not res.confident
    assert res.method.endswith("(unsure)") and not res.method.startswith("axes")
    assert rotation_angle_deg(res.alignment.rotation, r.T) < 10.0


def test_a_closed_mouth_breaks_an_upside_down_tie():
    """Two fits of a closed-mouth head that cost the same, upright and turned upside down about the
    nose: without an opening to tell them apart, the lip contact line that can be cut open below the
    fitted nose decides (the upside-down pose has none there)."""
    from scantalk.geometry.face.pose_cues import best_by_cues

    head = procedural_head(seed=3, resolution=3000, mouth_opening=False)
    v, f = head.vertices, head.faces
    nose = reference_face().nose_tip
    flip = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    upright = (0.004, 1.0, np.eye(3), np.zeros(3), 0.8, 2.0, "upright")
    upside_down = (0.004, 1.0, flip, nose - flip @ nose, 0.8, 2.0, "upside-down")
    fits = [upside_down, upright]  # the tie goes to the first one listed without the cue
    assert best_by_cues(fits, v, v, f, [], np.zeros(3), 1.0, no_rival_m=0.015)[0][6] == "upside-down"
    best, margin, _, _ = best_by_cues(fits, v, v, f, [], np.zeros(3), 1.0, lips=True, no_rival_m=0.015)
    assert best[6] == "upright+lip-line" and margin > 0.0009


def test_a_mouth_opening_counts_only_with_the_mesh_nose_above_it():
    """The mouth cue of the pose fit: a head turned upside down about its own mouth puts the opening
    just where an upright mouth lies below the reference nose, but the mesh's nose is then below it, so
    the cue must not count it (an open smile's poor upside-down fit took the bonus that way)."""
    from scantalk.geometry.face.features import mouth_opening_loop
    from scantalk.geometry.face.pose_cues import has_mouth_below_nose
    from scantalk.geometry.topology import boundary_loops

    head = procedural_head(seed=3, resolution=3000)
    v, f = head.vertices, head.faces
    loops = [lp for lp in boundary_loops(f) if len(lp) >= 6]
    mouth = v[mouth_opening_loop(v, f)].mean(axis=0)
    flip = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    upright = (0.004, 1.0, np.eye(3), np.zeros(3))
    about_mouth = (0.004, 1.0, flip, mouth - flip @ mouth)
    turned = v @ flip.T + (mouth - flip @ mouth)
    # the opening alone passes the reference-frame test in both poses ...
    assert mouth_opening_loop(turned, f, reference_face().nose_tip, loops=loops) is not None
    # ... the mesh's own nose tells them apart
    assert has_mouth_below_nose(v, f, loops, np.zeros(3), 1.0, upright)
    assert not has_mouth_below_nose(v, f, loops, np.zeros(3), 1.0, about_mouth)


def test_hypotheses_with_one_rotation_but_far_apart_are_both_refined():
    # a fit slid down the face by a nose's height can have about the right rotation and the lower
    # coarse cost: it must not hide the right fit from the refinement
    from scantalk.geometry.face.pose import _distinct, _turn

    r = _turn("x", 5.0)
    right = (0.006, 1.0, r, np.zeros(3), "right")
    slid = (0.005, 1.0, _turn("x", 12.0), np.array([0.0, -0.045, 0.0]), "slid")
    near = (0.0055, 1.0, _turn("x", 9.0), np.array([0.0, -0.041, 0.0]), "near")
    turned = (0.007, 1.0, _turn("z", 180.0) @ r, np.zeros(3), "turned")
    kept = [h[4] for h in _distinct(sorted([right, slid, near, turned], key=lambda h: h[0]), 5)]
    assert kept == ["slid", "right", "turned"]  # "near" is 4 mm and 3 degrees from "slid": a duplicate


def test_the_raw_scan_turned_at_random_is_not_fitted_upside_down(shared_file):
    # the pose benchmark's seed-1 case 4 of the raw 47k-vertex scan: the right pose was hidden by a fit
    # slid down the face with about its rotation, and an upside-down fit won (177 degrees off)
    from scantalk.geometry.repair import repair_mesh

    mesh = repair_mesh(read_mesh(shared_file("data/meshes/scans/head_scan_47k.obj"))).mesh
    r = Rotation.random(random_state=1640035631).as_matrix()
    user = mesh.vertices @ r.T + np.array([0.1336, 0.4849, -0.2532])
    res = estimate_alignment(user, mesh.faces)
    assert rotation_angle_deg(res.alignment.rotation, r.T) < 10.0
