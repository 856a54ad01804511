"""Mask readers and lip / upper-face regions found on any topology."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import scipy.io

from scantalk.data.masks import (
    find_dataset_masks,
    load_regions,
    read_landmarks,
    read_vertex_mask,
)
from scantalk.errors import DataError
from scantalk.geometry.io import read_mesh
from scantalk.geometry.regions import (
    boundary_loops,
    find_lip_and_upper_regions,
    lip_and_upper_regions,
)
from tests.support.meshes import grid_mesh, icosphere, synthetic_face


def _iou(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    sa, sb = set(a.tolist()), set(b.tolist())
    return len(sa & sb) / len(sa | sb), len(sa & sb) / len(sb)


# ------------------------------------------------------------------------------------------- readers
def test_mat_is_one_based_and_npy_txt_are_zero_based(tmp_path):
    idx = np.array([0, 4, 7, 9])
    scipy.io.savemat(tmp_path / "lips.mat", {"lips_idx": (idx + 1).astype(np.uint16)[:, None]})
    np.save(tmp_path / "m.npy", idx)
    (tmp_path / "m.txt").write_text("0, 4, 7,\n9")
    for name in ("lips.mat", "m.npy", "m.txt"):
        np.testing.assert_array_equal(read_vertex_mask(tmp_path / name, 10), idx)
    (tmp_path / "one.txt").write_text("1 5 8 10")
    np.testing.assert_array_equal(read_vertex_mask(tmp_path / "one.txt", 10, one_based=True), [0, 4, 7, 9])


def test_bool_weights_and_pickle_masks(tmp_path):
    mask = np.zeros(6, bool)
    mask[[1, 3]] = True
    np.save(tmp_path / "b.npy", mask)
    np.testing.assert_array_equal(read_vertex_mask(tmp_path / "b.npy", 6), [1, 3])
    (tmp_path / "w.txt").write_text("\n".join(["0.1", "0.9", "0.2", "0.7", "0.0", "0.3"]))
    np.testing.assert_array_equal(read_vertex_mask(tmp_path / "w.txt", 6), [1, 3])
    (tmp_path / "r.pkl").write_bytes(pickle.dumps({"lips": np.array([2, 5]), "eyes": np.array([0])}, protocol=2))
    np.testing.assert_array_equal(read_vertex_mask(tmp_path / "r.pkl", 6, key="lips"), [2, 5])
    with pytest.raises(DataError, match="key="):
        read_vertex_mask(tmp_path / "r.pkl", 6)


def test_masks_are_validated_against_the_vertex_count(tmp_path):
    np.save(tmp_path / "m.npy", np.array([1, 5, 10]))
    with pytest.raises(DataError, match="m.npy.*outside the mesh's 10 vertices.*1-based"):
        read_vertex_mask(tmp_path / "m.npy", 10)
    (tmp_path / "e.txt").write_text("")
    with pytest.raises(DataError, match="empty"):
        read_vertex_mask(tmp_path / "e.txt")
    with pytest.raises(DataError, match="no such mask file"):
        read_vertex_mask(tmp_path / "missing.npy")
    scipy.io.savemat(tmp_path / "z.mat", {"lips_idx": np.array([[0], [3]])})  # 0 in a 1-based file
    with pytest.raises(DataError, match="negative"):
        read_vertex_mask(tmp_path / "z.mat")


def test_landmarks_keep_file_order(tmp_path):
    (tmp_path / "lm.txt").write_text("9\n2\n5\n2\n")
    np.testing.assert_array_equal(read_landmarks(tmp_path / "lm.txt", 10), [9, 2, 5, 2])


def test_find_dataset_masks(tmp_path):
    (tmp_path / "masks").mkdir()
    np.save(tmp_path / "masks" / "mouth_indices.npy", np.arange(3))
    np.save(tmp_path / "upper_indices.npy", np.arange(3))
    lip, upper = find_dataset_masks(tmp_path, "biwi6")
    assert lip.name == "mouth_indices.npy" and upper.parent == tmp_path
    assert find_dataset_masks(tmp_path, "vocaset") == (None, None)


# ------------------------------------------------------------------------------------------- topology
def test_boundary_loops():
    assert boundary_loops(icosphere(1)[1], 42) == []
    v, f = grid_mesh(6)
    loops = boundary_loops(f, len(v))
    assert len(loops) == 1 and len(loops[0]) == 20  # the square's rim
    # cut a hole: remove the faces around an interior vertex -> a second loop
    inner = 2 * 6 + 2
    keep = ~np.any(f == inner, axis=1)
    loops = boundary_loops(f[keep], len(v))
    assert [len(x) for x in loops] == [20, 6]


@pytest.mark.parametrize("with_mouth", [True, False])
def test_regions_found_on_a_generated_face(with_mouth):
    v, f, truth = synthetic_face(with_mouth)
    r = find_lip_and_upper_regions(v, f)
    assert r.derived and r.details["method"] == ("mouth-loop" if with_mouth else "profile")
    assert abs(r.details["mouth_centre"][1] + 0.045) < 0.008
    assert _iou(r.lip_idx, truth)[0] > 0.4
    up = v[r.upper_idx]
    assert up[:, 1].min() > -0.03 and np.median(up[:, 1]) > 0.0  # above the mouth, around the nose and up
    lip2, up2 = lip_and_upper_regions(v, f)
    np.testing.assert_array_equal(lip2, r.lip_idx)


def test_load_regions_names_files_or_says_derived(tmp_path):
    v, f, _ = synthetic_face(True)
    np.save(tmp_path / "lips.npy", np.arange(5))
    r = load_regions(v, f, lip_mask=tmp_path / "lips.npy")
    assert r.lip_source.endswith("lips.npy") and r.upper_source.startswith("derived:") and r.derived
    assert r.to_dict()["lip_vertices"] == 5


# ------------------------------------------------------------------------------------------- real masks
CASES = [
    ("data/meshes/flame/FLAME_sample.ply", "data/masks/vocaset/FLAME_lips_idx.mat", "data/masks/vocaset/upper_mask.npy",
     0.8, 0.9),
    ("data/meshes/biwi6_templates/F1.obj", "data/masks/biwi6/mouth_indices.npy", "data/masks/biwi6/upper_indices.npy",
     0.7, None),
    ("data/meshes/multiface_templates/20171024.ply", "data/masks/multiface/mouth_indices.npy",
     "data/masks/multiface/upper_indices.npy", 0.7, None),
]


@pytest.mark.shared
@pytest.mark.parametrize("mesh_rel,lip_rel,upper_rel,lip_iou,upper_iou", CASES)
@pytest.mark.parametrize("use_faces", [True, False])
def test_derived_regions_overlap_the_published_masks(shared_file, mesh_rel, lip_rel, upper_rel, lip_iou, upper_iou,
                                                     use_faces):
    mesh = read_mesh(shared_file(mesh_rel))
    lips = read_vertex_mask(shared_file(lip_rel), mesh.num_vertices)
    upper = read_vertex_mask(shared_file(upper_rel), mesh.num_vertices)
    r = find_lip_and_upper_regions(mesh.vertices, mesh.faces if use_faces else None)
    assert r.details["method"] == ("mouth-loop" if use_faces else "profile")
    iou, recall = _iou(r.lip_idx, lips)
    assert iou > lip_iou and recall > 0.85, (iou, recall)
    iou_u, recall_u = _iou(r.upper_idx, upper)
    if upper_iou is not None:
        assert iou_u > upper_iou, iou_u
    else:  # BIWI_6 / Multiface upper masks are the forehead only: ours (forehead + eyes + nose) contains them
        assert recall_u > 0.95, recall_u
    assert not set(r.upper_idx.tolist()) & set(lips.tolist()) or len(set(r.upper_idx) & set(lips)) < 0.05 * len(lips)


@pytest.mark.shared
def test_published_mask_files_read_with_their_conventions(shared_file):
    lips = read_vertex_mask(shared_file("data/masks/vocaset/FLAME_lips_idx.mat"), 5023)
    assert lips.size == 371 and lips.min() == 1572 and lips.max() == 3928  # 1-based file, shifted
    assert read_vertex_mask(shared_file("data/masks/biwi_full/lve.txt"), 23370).size == 4996
    assert read_vertex_mask(shared_file("data/masks/biwi_full/fdd.txt"), 23370).size == 7784
    lm = read_landmarks(shared_file("data/masks/flame/landmarks68.txt"), 5023)
    assert lm.size == 68 and lm[0] == 2210
    w = read_vertex_mask(shared_file("data/masks/meshtalk/forehead_mask.txt"), 6172)
    assert 0 < w.size < 6172
    with pytest.raises(DataError, match="another topology"):
        read_vertex_mask(shared_file("data/masks/vocaset/upper_mask.npy"), 3895)


@pytest.mark.shared
def test_derived_regions_on_a_remeshed_flame_match_the_transferred_masks(shared_file):
    from scipy.spatial import cKDTree

    flame = read_mesh(shared_file("data/meshes/flame/FLAME_sample.ply"))
    remeshed = read_mesh(shared_file("data/meshes/flame/FLAME_sample_remeshed.ply"))
    lips = read_vertex_mask(shared_file("data/masks/vocaset/FLAME_lips_idx.mat"), 5023)
    upper = read_vertex_mask(shared_file("data/masks/vocaset/upper_mask.npy"), 5023)
    nearest = cKDTree(flame.vertices).query(remeshed.vertices)[1]
    r = find_lip_and_upper_regions(remeshed.vertices, remeshed.faces)
    assert _iou(r.lip_idx, np.flatnonzero(np.isin(nearest, lips)))[0] > 0.75
    assert _iou(r.upper_idx, np.flatnonzero(np.isin(nearest, upper)))[0] > 0.85
