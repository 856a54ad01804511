"""Procedural heads, the mouth rig and articulation timing: lips close on p/b/m, the jaw opens on open vowels."""

from __future__ import annotations

import numpy as np
import pytest

from scantalk.data import tts as speech
from scantalk.data.synthetic.articulation import (
    PARAMS,
    Style,
    num_frames_for_duration,
    phones_to_tracks,
    segments_from_phones,
)
from scantalk.data.synthetic.head import TRIANGULATIONS, HeadParams, procedural_head
from scantalk.data.synthetic.phonemes import BILABIAL, OPEN_VOWELS
from scantalk.data.synthetic.rig import FaceRig, locate_mouth
from scantalk.geometry.topology import boundary_loops
from scantalk.errors import ConfigError, MeshError
from scantalk.geometry.mesh import Mesh

FPS = 30.0


@pytest.fixture(scope="module")
def head() -> Mesh:
    return procedural_head(seed=0, resolution=3000, triangulation="grid-alt")


@pytest.fixture(scope="module")
def rig(head) -> FaceRig:
    return FaceRig.build(head)


@pytest.mark.parametrize("tri", TRIANGULATIONS)
def test_procedural_head_has_a_mouth_opening_in_the_voca_frame(tri):
    m = procedural_head(seed=5, resolution=2500, triangulation=tri)
    v = m.vertices
    assert 2000 < m.num_vertices < 3200
    assert 0.2 < np.ptp(v[:, 1]) < 0.3 and abs(v[:, 0].mean()) < 0.005  # ~0.24 m tall, centred
    loops = boundary_loops(m.faces)
    mouth = locate_mouth(m)
    assert mouth.method == "opening" and len(loops) == 2  # the mask's rim and the mouth slit
    assert -0.06 < mouth.centre[1] < -0.03 and mouth.centre[2] > 0.04
    assert 0.015 < mouth.half_width < 0.035
    # outward orientation: the face normals at the front point +z
    f = m.faces
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    front = np.abs(v[f].mean(1)[:, 0]) < 0.02
    assert np.mean(n[front, 2] > 0) > 0.95
    # deterministic; a different seed is a different face
    assert np.array_equal(procedural_head(seed=5, resolution=2500, triangulation=tri).vertices, v)
    assert HeadParams.random(5) != HeadParams.random(6)


def test_bad_head_options():
    with pytest.raises(ConfigError):
        procedural_head(triangulation="hex")
    with pytest.raises(ConfigError):
        procedural_head(resolution=10)


def test_rig_poses_move_the_mouth_and_keep_the_upper_head_still(rig):
    poses = np.zeros((6, len(PARAMS)))
    poses[1, 0] = 1.0            # jaw open
    poses[2, :2] = (0.2, 1.0)    # closed lips, jaw a little open
    poses[3, 2] = 1.0            # rounded
    poses[4, 3] = 1.0            # spread
    poses[5, 4] = 1.0            # f/v tuck
    verts = rig.animate(poses)
    assert verts.dtype == np.float32 and verts.shape == (6, rig.num_vertices, 3)
    disp = np.linalg.norm(verts - rig.rest[None], axis=-1)
    assert disp[0].max() < 1e-6
    chin = np.argmin(np.where(np.abs(rig.rest[:, 0]) < 0.01, rig.rest[:, 1] + 10 * (rig.rest[:, 2] < 0.03), 1e9))
    assert 0.010 < disp[1, chin] < 0.016  # the jaw opens ~1-1.5 cm at the chin
    assert all(disp[k].max() > 0.002 for k in range(2, 6))  # every parameter moves mm-scale
    upper = rig.rest[:, 1] > rig.mouth.centre[1] + 0.05
    assert disp[:, upper].max() < 5e-5
    gap = rig.lip_gap(verts)
    assert gap[0] > 0.0015  # lips rest apart
    assert gap[1] > gap[0] + 0.008  # jaw open parts the lips
    assert gap[2] < 1e-4  # closure: the lips meet
    # rounding narrows the mouth and pushes the lips forward
    c1, c2 = rig.mouth.corners
    width = lambda x: np.linalg.norm(x[c1] - x[c2])  # noqa: E731
    assert width(verts[3]) < 0.85 * width(verts[0]) and width(verts[4]) > 1.1 * width(verts[0])
    iu, _ = rig.centre_pair()
    assert verts[3, iu, 2] - rig.rest[iu, 2] > 0.003


def _tracks_and_gap(rig, utt, style=None, rng=None):
    T = num_frames_for_duration(utt.duration, FPS)
    phones = [(p.symbol, p.start, p.end) for p in utt.phones]
    tracks = phones_to_tracks(phones, T, FPS, style=style, rng=rng)
    verts = rig.animate(tracks)
    return tracks, verts, rig.lip_gap(verts), segments_from_phones(phones)


@pytest.mark.skipif(not speech.espeak_available(), reason="needs espeak-ng")
@pytest.mark.parametrize("style_seed", [None, 3])
def test_lips_close_on_bilabials_and_jaw_opens_on_open_vowels_within_one_frame(rig, style_seed):
    utt = speech.synthesize("Bob bought a map of Paris, and Pam made a pie by the harbour.",
                            speech.Voice("en-us", rate=160))
    style = None if style_seed is None else Style.random(np.random.default_rng(style_seed))
    rng = None if style_seed is None else np.random.default_rng(style_seed)
    tracks, verts, gap, segs = _tracks_and_gap(rig, utt, style, rng)
    t = np.arange(len(gap)) / FPS
    rest_gap = float(rig.lip_gap(rig.rest[None].astype(np.float32))[0])
    chin_drop = rig.rest[None, :, 1] - verts[:, :, 1]
    chin = np.argmax(chin_drop.max(0))
    bilabials = [s for s in segs if s.viseme == BILABIAL]
    assert len(bilabials) >= 8
    for s in bilabials:
        win = (t > s.start - 0.12) & (t < s.end + 0.12)
        near = (t >= s.start - 1 / FPS) & (t <= s.end + 1 / FPS)
        # the gap reaches its minimum (over +-120 ms) within one frame of the phone, and the lips seal
        assert gap[near].min() <= gap[win].min() + 1e-6, (s, gap[win])
        assert gap[near].min() < 0.1 * rest_gap
    opens = [s for s in segs if s.viseme in OPEN_VOWELS and s.end - s.start > 0.06]
    assert len(opens) >= 4
    for s in opens:
        win = (t > s.start - 0.1) & (t < s.end + 0.1)
        k = np.nonzero(win)[0][np.argmax(chin_drop[win, chin])]
        assert s.start - 1 / FPS <= t[k] <= s.end + 1 / FPS, (s, t[k])  # the jaw peaks during the vowel
        assert chin_drop[k, chin] > 0.003  # several mm
        assert gap[k] > 2 * rest_gap


def test_articulation_tracks_follow_targets_and_validate():
    phones = [("_", 0.0, 0.2), ("m", 0.2, 0.3), ("A:", 0.3, 0.55), ("u:", 0.55, 0.8), ("f", 0.8, 0.9), ("_", 0.9, 1.2)]
    tr = phones_to_tracks(phones, 36, FPS)
    assert tr.shape == (36, 5) and tr.min() >= 0 and tr.max() <= 1
    at = lambda s: tr[int(round(s * FPS))]  # noqa: E731
    assert at(0.25)[1] > 0.95 and at(0.42)[1] < 0.05  # closed on m, open on A:
    assert at(0.42)[0] > 0.6 and at(0.05)[0] < 0.1
    assert at(0.68)[2] > 0.7 and at(0.85)[4] > 0.8
    arpa = phones_to_tracks([("SIL", 0, 0.2), ("M", 0.2, 0.3), ("AA1", 0.3, 0.55)], 18, FPS, alphabet="arpabet")
    assert arpa[int(0.25 * FPS), 1] > 0.95
    with pytest.raises(ConfigError):
        phones_to_tracks([("m", 0.3, 0.2)], 10, FPS)
    with pytest.raises(ConfigError):
        phones_to_tracks(phones, 10, FPS, style=Style(jitter=0.01))  # jitter needs an rng


def test_rig_rejects_point_clouds_and_bad_tracks(rig):
    with pytest.raises(MeshError):
        FaceRig.build(Mesh(np.zeros((10, 3))))
    with pytest.raises(MeshError):
        rig.displacements(np.zeros((4, 3)))


@pytest.mark.parametrize("rel", ["vocaset_templates/FaceTalk_170725_00137_TA.ply", "biwi6_templates/F1.obj",
                                 "multiface_templates/20171024.ply", "flame/FLAME_sample_remeshed.ply",
                                 "other_topologies/thanos.ply"])
def test_rig_on_real_meshes_finds_the_opening_and_closes_the_lips(shared_file, rel):
    from scantalk.geometry.io import read_mesh

    mesh = read_mesh(shared_file(f"data/meshes/{rel}"))
    rig = FaceRig.build(mesh)
    assert rig.mouth.method == "opening"
    poses = np.array([[0, 0, 0, 0, 0], [1, 0, 0, 0, 0], [0.2, 1, 0, 0, 0]], float)
    verts = rig.animate(poses)
    gap = rig.lip_gap(verts)
    iu, il = rig.centre_pair()
    vertical = verts[:, iu, 1] - verts[:, il, 1]
    assert vertical[1] > vertical[0] + 0.005  # the jaw parts the lips
    assert gap[2] < 0.3 * gap[0] + 1e-3  # closure brings them together
    disp = np.linalg.norm(verts - rig.rest[None], axis=-1)
    assert 0.008 < disp[1].max() < 0.02
    assert disp[:, rig.rest[:, 1] > rig.mouth.centre[1] + 0.06].max() < 1e-4


def test_rig_falls_back_to_geometry_on_meshes_with_closed_lips():
    head = procedural_head(seed=1, resolution=2500, triangulation="jitter", mouth_opening=False)
    assert len(boundary_loops(head.faces)) == 1  # only the mask's rim
    rig = FaceRig.build(head)
    assert rig.mouth.method == "lip-line" and not rig.mouth.has_opening
    assert abs(rig.mouth.centre[1] - HeadParams.random(1).mouth_y) < 0.003  # the groove between the lips
    verts = rig.animate(np.array([[0, 0, 0, 0, 0], [1, 0, 0, 0, 0], [0, 0, 1, 0, 0]], float))
    disp = np.linalg.norm(verts - rig.rest[None], axis=-1)
    assert disp[1].max() > 0.008 and disp[2].max() > 0.003
    assert disp[:, rig.rest[:, 1] > rig.mouth.centre[1] + 0.05].max() < 5e-5


def test_rig_uses_landmarks_when_given_and_there_is_no_opening():
    p = HeadParams.random(2)
    head = procedural_head(seed=2, resolution=2500, mouth_opening=False)
    v = head.vertices
    near = lambda x, y: int(np.argmin(np.where(v[:, 2] > 0.03, np.hypot(v[:, 0] - x, v[:, 1] - y), 9)))  # noqa: E731
    lm = np.zeros(68, np.int64)
    lm[48], lm[54] = near(-0.024, p.mouth_y), near(0.024, p.mouth_y)
    for i, x in zip((61, 62, 63), (-0.008, 0.0, 0.008)):
        lm[i] = near(x, p.mouth_y + 0.001)
    for i, x in zip((67, 66, 65), (-0.008, 0.0, 0.008)):
        lm[i] = near(x, p.mouth_y - 0.001)
    mouth = locate_mouth(head, landmarks68=lm)
    assert mouth.method == "landmarks" and mouth.corners == (lm[48], lm[54])
    assert abs(mouth.centre[1] - p.mouth_y) < 0.003
    with pytest.raises(MeshError):
        locate_mouth(head, landmarks68=np.arange(10))
