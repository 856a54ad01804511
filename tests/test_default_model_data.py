"""The default model's sealed training faces (scripts/default_model_data.py): a slit face zipped
shut and cut open again, with the ground truth of each side of the cut."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scantalk.data.synthetic.head import procedural_head
from scantalk.geometry.face.features import mouth_opening_loop
from scantalk.geometry.io import write_mesh
from scantalk.geometry.topology import boundary_loops
from tests.support.scripts import load_script

data = load_script("scripts/default_model_data.py")


@pytest.fixture(scope="module")
def face():
    return procedural_head(seed=7, resolution=2500)


def _arcs(mesh):
    v = mesh.vertices
    loop = mouth_opening_loop(v, mesh.faces)
    i0, i1 = int(np.argmin(v[loop, 0])), int(np.argmax(v[loop, 0]))
    rolled = np.roll(loop, -i0)
    k = (i1 - i0) % len(loop)
    a, b = set(rolled[: k + 1].tolist()), set(np.concatenate([rolled[k:], rolled[:1]]).tolist())
    return (a, b) if v[list(a), 1].mean() > v[list(b), 1].mean() else (b, a)


def test_the_sealed_face_is_cut_open_again_with_each_side_moving_like_its_lip(face):
    cut, sources = data.sealed_cut_face(face)
    nv = face.num_vertices
    k = cut.num_vertices - nv
    assert k >= 3 and sources.shape == (cut.num_vertices,)
    # the copies sit on the contact path's vertices; the cut opens a slit again (as many loops as the slit face)
    np.testing.assert_array_equal(cut.vertices[:nv], face.vertices)
    assert len(boundary_loops(cut.faces)) == len(boundary_loops(face.faces))
    upper, lower = _arcs(face)
    corners = upper & lower
    index = {tuple(p): i for i, p in enumerate(face.vertices)}
    path = np.array([index[tuple(p)] for p in cut.vertices[nv:]])
    moved = 0
    for j, p in enumerate(path):
        p = int(p)
        if p in corners or (p not in upper and p not in lower):
            assert sources[nv + j] == p and sources[p] == p
        elif p in upper:  # the copy carries the lower side: lower-lip motion; the vertex keeps its own
            assert sources[nv + j] in lower and sources[p] == p
            moved += 1
        else:  # a lower-lip vertex: its copy keeps its motion, the vertex (upper side) takes the upper lip's
            assert sources[nv + j] == p and sources[p] in upper
            moved += 1
    assert moved > 0, "the fixture's contact path should run along the slit somewhere"
    others = np.setdiff1d(np.arange(nv), path)
    np.testing.assert_array_equal(sources[others], others)


def test_build_sealed_writes_a_readable_dataset_with_the_mapped_ground_truth(face, tmp_path):
    import soundfile

    from scantalk.data.datasets import GenericDataset

    src = tmp_path / "lowres"
    (src / "meshes").mkdir(parents=True)
    write_mesh(src / "meshes" / "head-d0.ply", face)
    rng = np.random.default_rng(0)
    t = 6
    disp = rng.normal(scale=0.002, size=(t, face.num_vertices, 3))
    names = ["s0-d0", "s1-d0"]
    for name in names:
        seq = src / "sequences" / name
        seq.mkdir(parents=True)
        np.save(seq / "vertices.npy", (face.vertices[None] + disp).astype(np.float32))
        soundfile.write(str(seq / "audio.wav"), np.zeros(3200, np.float32), 16000)
        (seq / "meta.json").write_text(json.dumps({"neutral": "meshes/head-d0.ply", "topology": "head-d0",
                                                   "audio": "audio.wav", "vertices": "vertices.npy", "fps": 30.0}))
    # a validation sequence as build_lowres writes it: absolute paths into the full-resolution dataset
    full = tmp_path / "data"
    (full / "v0").mkdir(parents=True)
    write_mesh(full / "head.ply", face)
    np.save(full / "v0" / "vertices.npy", (face.vertices[None] - disp).astype(np.float32))
    soundfile.write(str(full / "v0" / "audio.wav"), np.zeros(3200, np.float32), 16000)
    (src / "sequences" / "v0").mkdir(parents=True)
    (src / "sequences" / "v0" / "meta.json").write_text(json.dumps(
        {"neutral": str(full / "head.ply"), "topology": "head", "audio": str(full / "v0" / "audio.wav"),
         "vertices": str(full / "v0" / "vertices.npy"), "fps": 30.0, "split": "val"}))
    (src / "dataset.json").write_text(json.dumps({"format": "scantalk-generic", "version": 1, "name": "t",
                                                  "splits": {"train": names, "val": ["v0"], "test": []}}))
    assert data.build_sealed(src, tmp_path / "train_only")["splits"]["val"] == []
    summary = data.build_sealed(src, tmp_path / "sealed", val=True)
    assert summary["splits"]["train"] == [f"{n}-sealed" for n in names] and summary["skipped_faces"] == []
    assert summary["splits"]["val"] == ["v0-sealed"] and summary["val_faces"] == ["head-sealed"]
    cut, sources = data.sealed_cut_face(face)
    ds = GenericDataset(tmp_path / "sealed")
    s = ds[0]
    assert s.template.shape == (cut.num_vertices, 3) and len(s.faces) == len(cut.faces)
    np.testing.assert_allclose(s.vertices - s.template[None], disp[:, sources], atol=2e-6)
    assert s.audio.shape[0] == 3200
    sealed = GenericDataset(tmp_path / "sealed")
    v = sealed.subset(sealed.splits["val"])[0]  # the validation face, sealed and cut the same way
    assert v.template.shape == (cut.num_vertices, 3)
    np.testing.assert_allclose(v.vertices - v.template[None], -disp[:, sources], atol=2e-6)


def test_a_face_too_coarse_to_cut_falls_back_to_its_full_resolution_source(face, tmp_path):
    import soundfile

    from scantalk.data.datasets import GenericDataset

    closed = procedural_head(seed=7, resolution=1200, mouth_opening=False)  # no slit: nothing to seal
    assert data.sealed_cut_face(closed) is None
    source, src = tmp_path / "data", tmp_path / "lowres"
    (source / "meshes").mkdir(parents=True)
    (src / "meshes").mkdir(parents=True)
    write_mesh(source / "meshes" / "head.ply", face)
    write_mesh(src / "meshes" / "head-d0.ply", closed)
    disp = np.random.default_rng(1).normal(scale=0.002, size=(5, face.num_vertices, 3))
    (source / "sequences" / "s0").mkdir(parents=True)
    np.save(source / "sequences" / "s0" / "vertices.npy", (face.vertices[None] + disp).astype(np.float32))
    seq = src / "sequences" / "s0-d0"
    seq.mkdir(parents=True)
    np.save(seq / "vertices.npy", np.repeat(closed.vertices[None], 5, 0).astype(np.float32))
    soundfile.write(str(seq / "audio.wav"), np.zeros(1600, np.float32), 16000)
    (seq / "meta.json").write_text(json.dumps({"neutral": "meshes/head-d0.ply", "decimated_from": "meshes/head.ply",
                                               "audio": "audio.wav", "vertices": "vertices.npy", "fps": 30.0}))
    (src / "dataset.json").write_text(json.dumps({"format": "scantalk-generic", "version": 1, "name": "t",
                                                  "source": str(source),
                                                  "splits": {"train": ["s0-d0"], "val": [], "test": []}}))
    summary = data.build_sealed(src, tmp_path / "sealed")
    assert summary["full_resolution_faces"] == ["head"] and summary["skipped_faces"] == []
    cut, sources = data.sealed_cut_face(face)
    s = GenericDataset(tmp_path / "sealed")[0]
    assert s.template.shape == (cut.num_vertices, 3)  # the full-resolution cut face, not the coarse one
    np.testing.assert_allclose(s.vertices - s.template[None], disp[:, sources], atol=2e-6)
