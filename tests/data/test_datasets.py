"""Dataset adapters on generated fixtures in each EXACT published layout."""

from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pytest
import soundfile as sf

from scantalk.data.datasets import (
    Biwi6,
    GenericDataset,
    MixedPool,
    Multiface,
    Sequence,
    VocasetFaceFormer,
    VocasetOfficial,
    detect_format,
    open_dataset,
)
from scantalk.errors import DataError
from scantalk.safe_pickle import load_pickle, loads_pickle
from tests.support import datasets as fx

VOCA3 = fx.VOCASET_SUBJECTS[:2] + ["FaceTalk_170809_00138_TA"]


def test_vocaset_faceformer_layout_subsamples_60_to_30_fps(tmp_path):
    templates = fx.make_vocaset_faceformer(tmp_path, VOCA3, [1, 2, 21], frames60=12)
    ds = VocasetFaceFormer(tmp_path)
    assert len(ds) == 9 and ds.skipped == []
    assert ds.subjects == sorted(VOCA3)
    seq = ds["FaceTalk_170809_00138_TA_sentence21"]
    assert isinstance(seq, Sequence)
    assert seq.subject == "FaceTalk_170809_00138_TA" and seq.sentence == "sentence21"
    assert seq.fps == 30.0 and seq.dataset == "vocaset"
    assert seq.vertices.shape == (6, 5023, 3) and seq.vertices.dtype == np.float32
    stored = np.load(tmp_path / "vertices_npy" / "FaceTalk_170809_00138_TA_sentence21.npy").reshape(12, 5023, 3)
    np.testing.assert_allclose(seq.vertices, stored[::2], rtol=0, atol=1e-7)
    np.testing.assert_allclose(seq.template, templates["FaceTalk_170809_00138_TA"], atol=1e-6)
    assert seq.faces.shape[1] == 3 and seq.faces.max() < 5023
    assert seq.audio.dtype == np.float32 and abs(seq.audio.size - 3200) < 10  # 0.2 s at 16 kHz
    assert seq.topology == "vocaset/FaceTalk_170809_00138_TA"
    assert set(ds.neutrals()) == {f"vocaset/{s}" for s in VOCA3}
    assert detect_format(tmp_path) == "vocaset"
    # 60 fps is available too (no subsampling)
    assert VocasetFaceFormer(tmp_path, fps=60)[0].vertices.shape[0] == 12
    with pytest.raises(DataError, match="fps"):
        VocasetFaceFormer(tmp_path, fps=25)


def test_vocaset_official_layout_memory_maps_and_orders_frames(tmp_path):
    fx.make_vocaset_official(tmp_path, VOCA3[:2], [1, 3], frames60=10)
    ds = VocasetOfficial(tmp_path)
    assert isinstance(ds._verts, np.memmap) or isinstance(ds._verts.base, np.memmap)
    clone = pickle.loads(pickle.dumps(ds))  # what a spawned DataLoader worker gets: no memory map inside
    assert clone._verts is None and len(pickle.dumps(ds)) < 2_000_000
    np.testing.assert_array_equal(clone[1].vertices, ds[1].vertices)
    assert len(ds) == 4 and ds.names[0] == f"{sorted(VOCA3[:2])[0]}_sentence01"
    all_rows = np.load(tmp_path / "data_verts.npy")
    index = load_pickle(tmp_path / "subj_seq_to_idx.pkl")
    subj = VOCA3[1]
    seq = ds[f"{subj}_sentence03"]
    rows = [index[subj]["sentence03"][f] for f in sorted(index[subj]["sentence03"])][::2]
    np.testing.assert_array_equal(seq.vertices, all_rows[rows])
    assert seq.vertices.shape == (5, 5023, 3) and seq.fps == 30.0
    assert abs(seq.audio.size - 10 / 60 * 16000) < 10 and np.abs(seq.audio).max() > 0.2
    assert detect_format(tmp_path) == "vocaset-official"


def test_vocaset_needs_the_flame_faces_file(tmp_path):
    fx.make_vocaset_faceformer(tmp_path, VOCA3[:1], [1])
    os.remove(tmp_path / "FLAME_sample.ply")
    with pytest.raises(DataError, match="FLAME"):
        VocasetFaceFormer(tmp_path)
    other = tmp_path / "elsewhere"
    other.mkdir()
    ds = VocasetFaceFormer(tmp_path, faces_mesh=fx.flame_mesh(other))
    assert len(ds) == 1


def test_biwi6_layout_skips_emotional_takes(tmp_path):
    fx.make_biwi6(tmp_path, ["F1", "M6"], ["01", "02", "e01"], frames=10)
    ds = Biwi6(tmp_path)
    assert len(ds) == 4
    assert sorted(ds.names) == ["F1_01", "F1_02", "M6_01", "M6_02"]
    assert {n for n, _ in ds.excluded} == {"F1_e01", "M6_e01"} and ds.skipped == []
    assert all("emotional" in r for _, r in ds.excluded)
    seq = ds["M6_02"]
    assert seq.subject == "M6" and seq.sentence == "02" and seq.fps == 25.0
    assert seq.vertices.shape == (10, 3895, 3) and seq.template.shape == (3895, 3)
    assert seq.topology == "biwi6/M6"
    assert abs(seq.audio.size - 0.4 * 16000) < 10
    assert detect_format(tmp_path) == "biwi6"
    assert len(Biwi6(tmp_path, include_emotional=True)) == 6


def test_multiface_layout(tmp_path):
    fx.make_multiface(tmp_path, ["20171024", "20180105"], ["SEN_a", "SEN_b"], frames=9)
    ds = Multiface(tmp_path)
    assert len(ds) == 4
    seq = ds["20180105_SEN_b"]
    assert seq.subject == "20180105" and seq.sentence == "SEN_b" and seq.fps == 30.0
    assert seq.vertices.shape == (9, 5471, 3) and seq.faces.max() < 5471
    assert detect_format(tmp_path) == "multiface"
    stored = np.load(tmp_path / "vertices" / "20180105_SEN_b.npy").reshape(9, 5471, 3)
    np.testing.assert_array_equal(seq.vertices, stored)


def _generic(tmp_path, **over):
    seqs = {
        "a1": {"subject": "alice", "mesh": "m300", "fps": 30, "frames": 9, "phonemes": ["AH"]},
        "a2": {"subject": "alice", "mesh": "m300", "fps": 30, "frames": 6},
        "b1": {"subject": "bob", "mesh": "m420", "fps": 25, "frames": 10},
    }
    seqs.update(over)
    fx.make_generic(tmp_path, seqs, {"m300": 300, "m420": 420},
                    splits={"train": ["a1", "a2"], "val": [], "test": ["b1"]})
    return seqs


def test_generic_layout_per_sequence_mesh_and_fps(tmp_path):
    _generic(tmp_path)
    ds = GenericDataset(tmp_path)
    assert ds.name == "toy" and len(ds) == 3 and detect_format(tmp_path) == "generic"
    a1, b1 = ds["a1"], ds["b1"]
    assert a1.vertices.shape == (9, 300, 3) and a1.fps == 30.0 and a1.subject == "alice"
    assert b1.vertices.shape == (10, 420, 3) and b1.fps == 25.0
    assert a1.topology == ds["a2"].topology != b1.topology
    assert a1.meta["phonemes"] == ["AH"]
    assert ds.splits["test"] == ["b1"]
    assert len(ds.neutrals()) == 2


def test_mixed_pool_concatenates_topologies_and_fps(tmp_path):
    fx.make_biwi6(tmp_path / "biwi", ["F1"], ["01", "02"])
    _generic(tmp_path / "gen")
    fx.make_multiface(tmp_path / "mf", ["20171024"], ["s1"])
    pool = MixedPool([open_dataset(tmp_path / "biwi"), open_dataset(tmp_path / "gen"),
                      open_dataset(tmp_path / "mf")])
    assert len(pool) == 2 + 3 + 1
    assert pool.names[0] == "biwi6/F1_01" and pool.names[-1] == "multiface/20171024_s1"
    seqs = list(pool)
    assert {s.fps for s in seqs} == {25.0, 30.0}
    assert {s.vertices.shape[1] for s in seqs} == {3895, 300, 420, 5471}
    keys = pool.neutrals()
    assert len(keys) == 4 and {s.topology for s in seqs} == set(keys)
    assert pool[3].name == "a2" and pool[-1].dataset == "multiface"
    sub = pool.subset(["toy/b1", "multiface/20171024_s1"])
    assert sub.names == ["toy/b1", "multiface/20171024_s1"] and sub[0].name == "b1"
    with pytest.raises(DataError):
        MixedPool([open_dataset(tmp_path / "biwi"), open_dataset(tmp_path / "biwi")])


# ------------------------------------------------------------------------------------------- bad input
def test_missing_audio_and_wrong_vertex_count_are_reported_skips(tmp_path):
    fx.make_multiface(tmp_path, ["20171024"], ["s1", "s2", "s3"])
    os.remove(tmp_path / "wav" / "20171024_s2.wav")
    np.save(tmp_path / "vertices" / "20171024_s3.npy", np.zeros((9, 100 * 3), np.float32))
    ds = Multiface(tmp_path)
    assert ds.names == ["20171024_s1"]
    reasons = dict(ds.skipped)
    assert "20171024_s2.wav" in reasons["20171024_s2"] and "missing audio" in reasons["20171024_s2"]
    assert "20171024_s3.npy" in reasons["20171024_s3"] and "5471" in reasons["20171024_s3"]
    with pytest.raises(DataError, match="20171024_s2.wav"):
        Multiface(tmp_path, strict=True)


def test_nan_frames_quick_check_fails_at_load_and_full_check_skips(tmp_path):
    fx.make_biwi6(tmp_path, ["F2"], ["01", "02"])
    path = tmp_path / "vertices" / "F2_02.npy"
    v = np.load(path)
    v[3, 7] = np.nan
    np.save(path, v)
    ds = Biwi6(tmp_path)
    assert len(ds) == 2
    with pytest.raises(DataError, match="F2_02.npy.*NaN"):
        ds["F2_02"]
    assert ds.try_get("F2_02") is None and ds.skipped[-1][0] == "F2_02"
    full = Biwi6(tmp_path, check="full")
    assert full.names == ["F2_01"] and "NaN" in dict(full.skipped)["F2_02"]


def test_fps_mismatch_is_reported(tmp_path):
    _generic(tmp_path)
    meta_path = tmp_path / "sequences" / "a1" / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["fps"] = 60  # the data is 30 fps: frames last half as long as the audio
    meta_path.write_text(json.dumps(meta))
    ds = GenericDataset(tmp_path)
    assert "a1" not in ds.names and "fps mismatch" in dict(ds.skipped)["a1"]


def test_empty_or_missing_dataset_raises_data_error(tmp_path):
    with pytest.raises(DataError, match="no such dataset folder"):
        Biwi6(tmp_path / "nope")
    fx.make_biwi6(tmp_path / "b", ["F1"], ["01"])
    os.remove(tmp_path / "b" / "vertices" / "F1_01.npy")
    with pytest.raises(DataError, match="no usable biwi6 sequences.*F1_01.npy"):
        Biwi6(tmp_path / "b")


def test_corrupt_audio_in_generic_is_skipped_naming_the_file(tmp_path):
    _generic(tmp_path)
    (tmp_path / "sequences" / "a2" / "audio.wav").write_bytes(b"not audio")
    ds = GenericDataset(tmp_path)
    assert "audio.wav" in dict(ds.skipped)["a2"]


# ------------------------------------------------------------------------------------------- pickles
class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


def test_restricted_unpickler_refuses_code_execution(tmp_path):
    bad = tmp_path / "templates.pkl"
    bad.write_bytes(pickle.dumps({"x": _Evil()}))
    with pytest.raises(DataError, match="refused.*system"):
        load_pickle(bad)
    with pytest.raises(DataError, match="refused"):
        loads_pickle(pickle.dumps(np.random.default_rng))  # any non-numpy-array global
    # a VOCAset dataset with a malicious templates.pkl fails cleanly
    fx.make_vocaset_faceformer(tmp_path / "v", VOCA3[:1], [1])
    (tmp_path / "v" / "templates.pkl").write_bytes(pickle.dumps({VOCA3[0]: _Evil()}, protocol=2))
    with pytest.raises(DataError, match="refused"):
        VocasetFaceFormer(tmp_path / "v")


def test_restricted_unpickler_reads_numpy_and_containers():
    obj = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": [1, (2.5, "s")], "c": np.float64(3.0),
           "d": {"sample_rate": 22000, "audio": np.zeros(4, np.int16)}}
    for protocol in (2, 4, 5):
        out = loads_pickle(pickle.dumps(obj, protocol=protocol))
        np.testing.assert_array_equal(out["a"], obj["a"])
        assert out["b"] == [1, (2.5, "s")] and out["c"] == 3.0 and out["d"]["audio"].dtype == np.int16
    with pytest.raises(DataError, match="not a readable pickle"):
        loads_pickle(b"garbage")


@pytest.mark.shared
def test_shared_templates_are_used_in_fixtures(shared_file, tmp_path):
    shared_file("data/meshes/biwi6_templates/F1.obj")
    fx.make_biwi6(tmp_path, ["F1"], ["01"])
    seq = Biwi6(tmp_path)[0]
    # the real BIWI_6 template is in the VOCA frame (metres): a face about 0.1-0.3 m wide
    extent = seq.template.max(0) - seq.template.min(0)
    assert 0.05 < extent[0] < 0.4 and seq.faces.shape == (7539, 3)
    sf.info(tmp_path / "wav" / "F1_01.wav")
