"""Cutting a closed mouth open along the lip contact line for the model (scantalk.geometry.face.cut)."""

from __future__ import annotations

import numpy as np
import pytest

from scantalk.data.synthetic.head import procedural_head
from scantalk.geometry.face.cut import cut_mouth_open
from scantalk.geometry.face.features import mouth_opening_loop
from scantalk.geometry.topology import boundary_loops, edge_topology, inconsistent_edges
from tests.support.audio import voiced_tone


@pytest.fixture(scope="module")
def closed():
    return procedural_head(seed=3, resolution=3000, mouth_opening=False)


def test_a_closed_mouth_is_cut_along_the_lip_line_into_an_opening(closed):
    v, f = closed.vertices, closed.faces
    assert mouth_opening_loop(v, f) is None
    cut = cut_mouth_open(v, f)
    assert cut is not None
    V, K = closed.num_vertices, cut.source.size
    # the input's vertices first, then one copy per split path vertex; the same number of faces
    assert cut.num_vertices == V and cut.vertices.shape == (V + K, 3) and K >= 8
    assert np.array_equal(cut.vertices[:V], v) and np.array_equal(cut.vertices[V:], v[cut.source])
    assert cut.faces.shape == f.shape and np.isin(cut.source, cut.path[1:-1]).all()
    # the model now sees a mouth opening: a new boundary loop across the mouth, below the nose
    loop = mouth_opening_loop(cut.vertices, cut.faces)
    assert loop is not None and len(boundary_loops(cut.faces)) == len(boundary_loops(f)) + 1
    assert 0.04 < float(np.ptp(cut.vertices[loop, 0])) < 0.07
    # every vertex is used, no edge is shared by more than two faces, the orientation is kept
    assert np.array_equal(np.unique(cut.faces), np.arange(V + K))
    assert int(edge_topology(cut.faces).valence.max()) == 2
    assert inconsistent_edges(cut.faces) == inconsistent_edges(f)
    # the copies carry the faces below the line: the lower lip
    moved = np.isin(cut.faces, np.arange(V, V + K)).any(1)
    assert v[f[moved]].mean(axis=(0, 1))[1] < v[cut.path, 1].mean()



def test_the_lip_line_follows_one_groove_across_the_mouth(closed):
    """The chin's and the nose's grooves lie in the same strips; the line keeps the lips' in every one."""
    from scantalk.geometry.face.features import lip_line, nose_tip

    v, f = closed.vertices, closed.faces
    line = lip_line(v, nose_tip(v), f)
    assert line is not None and len(line) >= 9
    assert float(np.ptp(v[line, 1])) < 0.002 and float(np.ptp(v[line, 0])) > 0.04


def test_a_zipped_slit_is_cut_open_where_it_was():
    """A slit face with its slit sealed (the topology of a remesh or a scan) is cut along the old slit."""
    from scantalk.data.synthetic.transfer import seal_mouth

    slit = procedural_head(seed=2, resolution=3000)
    loop = mouth_opening_loop(slit.vertices, slit.faces)
    sealed = seal_mouth(slit, loop)
    cut = cut_mouth_open(sealed.vertices, sealed.faces)
    assert cut is not None
    # most of the path runs on the old slit (it may leave it near the corners)
    assert np.isin(cut.path, loop).mean() > 0.7
    assert cut.width_mm > 0.7 * 1000 * float(np.ptp(slit.vertices[loop, 0]))


@pytest.mark.parametrize("relative", ["data/meshes/flame/FLAME_sample.ply", "data/meshes/biwi6_templates/M6.obj",
                                      "data/meshes/multiface_templates/20181017.ply"])
def test_real_faces_with_their_slit_zipped_are_cut_between_the_lips(shared_file, relative):
    """Real registered faces roll their lips in: the slit lies deep behind the lips' front contact and
    the nearest vertex to the contact may sit on either lip; the cut must still be one clean slit."""
    from scantalk.data.synthetic.transfer import seal_mouth
    from scantalk.geometry.io import read_mesh

    face = read_mesh(shared_file(relative))
    loop = mouth_opening_loop(face.vertices, face.faces)
    sealed = seal_mouth(face, loop)
    cut = cut_mouth_open(sealed.vertices, sealed.faces)
    assert cut is not None and 35.0 < cut.width_mm < 65.0
    assert len(boundary_loops(cut.faces)) == len(boundary_loops(sealed.faces)) + 1
    # no new non-manifold edge (BIWI's faces come with two)
    assert (edge_topology(cut.faces).valence > 2).sum() == (edge_topology(sealed.faces).valence > 2).sum()
    # the cut runs between the lips: at the lip line's height, within the slit's height range
    ys = face.vertices[loop, 1]
    assert ys.min() - 0.003 < float(np.median(face.vertices[cut.path, 1])) < ys.max() + 0.003
    if "FLAME" in relative:
        lm = np.loadtxt(shared_file("data/masks/flame/landmarks68.txt")).astype(int)
        contact = 0.5 * (face.vertices[lm[62]] + face.vertices[lm[66]])
        mid = face.vertices[cut.path[np.argmin(np.abs(face.vertices[cut.path, 0] - contact[0]))]]
        assert np.linalg.norm(mid - contact) < 0.005

def test_merge_maps_cut_displacements_back_to_the_input_vertices(closed):
    cut = cut_mouth_open(closed.vertices, closed.faces)
    V, K = cut.num_vertices, cut.source.size
    rng = np.random.default_rng(0)
    disp = rng.normal(size=(4, V + K, 3))
    out = cut.merge(disp)
    assert out.shape == (4, V, 3)
    keep = np.setdiff1d(np.arange(V), cut.source)
    assert np.array_equal(out[:, keep], disp[:, keep])
    np.testing.assert_allclose(out[:, cut.source], 0.5 * (disp[:, cut.source] + disp[:, V:]))


def test_no_cut_where_there_is_an_opening_or_no_lip_line():
    slit = procedural_head(seed=3, resolution=3000)
    assert cut_mouth_open(slit.vertices, slit.faces) is None
    from tests.support.meshes import icosphere

    v, f = icosphere(3, 0.1)
    assert cut_mouth_open(v, f) is None


def test_animate_cuts_a_closed_mouth_for_the_model_and_keeps_the_users_mesh(closed, tiny_model_dir):
    from scantalk.pipeline import animate, prepare_face

    audio = (voiced_tone(0.6), 16000)
    anim = animate(closed, audio, model=tiny_model_dir)
    plain = animate(closed, audio, model=tiny_model_dir, mouth_cut=False)
    assert anim.vertices.shape == plain.vertices.shape == (anim.num_frames, closed.num_vertices, 3)
    assert anim.report["mouth_cut"]["duplicated_vertices"] > 0 and plain.report["mouth_cut"] is None
    assert any("cut open along the lip contact line" in w for w in anim.report["warnings"])
    assert any("cannot part" in w for w in plain.report["warnings"])
    # the model saw another surface: the motion differs, the faces are the user's
    assert not np.allclose(anim.vertices, plain.vertices)
    assert np.array_equal(anim.faces, closed.faces)
    face = prepare_face(closed)
    assert face.model_vertices.shape[0] == closed.num_vertices + face.cut.source.size
    np.testing.assert_allclose(animate(face, audio, model=tiny_model_dir).vertices, anim.vertices, atol=2e-6)


def test_both_engines_animate_the_cut_face_alike(closed):
    """The default model (Whisper tiny.en, BiLSTM) on the numpy engine and on torch."""
    from scantalk.pipeline import animate, prepare_face

    face = prepare_face(closed)
    audio = (voiced_tone(0.8), 16000)
    torch_path = animate(face, audio, engine="torch")  # also caches the Whisper conversion the numpy engine reads
    lite = animate(face, audio, engine="numpy")
    assert lite.report["runtime"]["engine"] == "numpy" and torch_path.report["mouth_cut"]
    motion = float(np.abs(torch_path.vertices - closed.vertices[None]).max())
    assert motion > 1e-4
    np.testing.assert_allclose(lite.vertices, torch_path.vertices, atol=1e-3 * motion)


def test_the_stream_cuts_like_the_offline_path(closed, tiny_model_dir):
    from scantalk.pipeline import animate, prepare_face
    from scantalk.stream import FaceStream

    audio = voiced_tone(1.2)
    face = prepare_face(closed)
    offline = animate(face, (audio, 16000), model=tiny_model_dir, window_s=1.0, overlap_s=0.4, encoder_window_s=2.0)
    stream = FaceStream(face, tiny_model_dir, window_s=1.0, lookahead_s=0.4, encoder_window_s=2.0, context_s=0.0)
    pieces = [stream.feed(audio[i : i + 3000]) for i in range(0, audio.shape[0], 3000)]
    pieces.append(stream.close())
    got = np.concatenate(pieces)
    assert got.shape == offline.vertices.shape == (offline.num_frames, closed.num_vertices, 3)
    np.testing.assert_allclose(got, offline.vertices, rtol=0, atol=1e-5)


def test_inspect_reports_the_cut_animate_would_make(closed):
    from scantalk.geometry.inspect import format_report, inspect_mesh

    info = inspect_mesh(closed)
    assert info["mouth_cut"]["duplicated_vertices"] == cut_mouth_open(closed.vertices, closed.faces).source.size
    assert "mouth cut for the model" in format_report(info)
    assert any("cuts it open along the lip contact line" in w for w in info["warnings"])
    slit = inspect_mesh(procedural_head(seed=3, resolution=3000))
    assert slit["mouth_cut"] is None and "mouth cut" not in format_report(slit)
