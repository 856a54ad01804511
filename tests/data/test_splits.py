"""Published split protocols applied by subject and sentence."""

from __future__ import annotations

import json

import pytest

from scantalk.data.datasets import (
    Biwi6,
    GenericDataset,
    MixedPool,
    Multiface,
    VocasetFaceFormer,
)
from scantalk.data.splits import (
    PROTOCOLS,
    SplitProtocol,
    get_protocol,
    select_split,
    split_dataset,
    split_names,
)
from scantalk.errors import DataError
from tests.support import datasets as fx


def test_scantalk_vocaset_protocol_lists_the_published_subjects():
    p = PROTOCOLS[("scantalk", "vocaset")]
    assert len(p.subjects["train"]) == 8 and len(p.subjects["val"]) == 2 and len(p.subjects["test"]) == 2
    assert set(p.subjects["train"]) | set(p.subjects["val"]) | set(p.subjects["test"]) == set(fx.VOCASET_SUBJECTS)
    assert p.subjects["test"] == ("FaceTalk_170809_00138_TA", "FaceTalk_170731_00024_TA")
    assert p.contains("test", "FaceTalk_170731_00024_TA", "sentence03")


def test_scantalk_and_faceformer_protocols_on_vocaset(tmp_path):
    subjects = ["FaceTalk_170728_03272_TA", "FaceTalk_170811_03275_TA", "FaceTalk_170809_00138_TA"]
    fx.make_vocaset_faceformer(tmp_path, subjects, [1, 20, 21, 40], frames60=6)
    ds = VocasetFaceFormer(tmp_path)
    st = split_dataset(ds, "scantalk")
    assert len(st["train"]) == 4 and len(st["val"]) == 4 and len(st["test"]) == 4
    assert st["test"].subjects == ["FaceTalk_170809_00138_TA"]
    ff = split_dataset(ds, "faceformer")
    assert len(ff["train"]) == 4  # train speakers: sentences 1-40
    assert sorted(n[-2:] for n in ff["val"].names) == ["21", "40"]  # val/test speakers: 21-40 only
    assert sorted(n[-2:] for n in ff["test"].names) == ["21", "40"]
    assert get_protocol("codetalker", "vocaset") is get_protocol("faceformer", "vocaset-official")


def test_biwi6_and_multiface_scantalk_splits(tmp_path):
    fx.make_biwi6(tmp_path / "b", ["F1", "F7", "M6"], ["01", "e01"], frames=5)
    names = split_names(Biwi6(tmp_path / "b"), "scantalk")
    assert names == {"train": ["F1_01"], "val": ["F7_01"], "test": ["M6_01"]}
    fx.make_multiface(tmp_path / "m", ["20171024", "20190521", "20180105"], ["a"], frames=5)
    names = split_names(Multiface(tmp_path / "m"), "scantalk")
    assert names == {"train": ["20171024_a"], "val": ["20190521_a"], "test": ["20180105_a"]}


def test_faceformer_biwi_splits_by_sentence(tmp_path):
    fx.make_biwi6(tmp_path, ["F2"], ["01", "32", "33", "40"], frames=5)
    names = split_names(Biwi6(tmp_path), "faceformer")
    assert names == {"train": ["F2_01", "F2_32"], "val": ["F2_33"], "test": ["F2_40"]}


def test_empty_split_raises(tmp_path):
    fx.make_biwi6(tmp_path, ["F1"], ["01"], frames=5)
    ds = Biwi6(tmp_path)
    assert len(select_split(ds, "train")) == 1
    with pytest.raises(DataError, match="split 'test'.*no sequences"):
        select_split(ds, "test")
    with pytest.raises(DataError, match="unknown split"):
        select_split(ds, "holdout")
    with pytest.raises(DataError, match="no split protocol"):
        get_protocol("nonsense", "biwi6")


def test_generic_dataset_uses_its_own_splits_and_json_protocols(tmp_path):
    fx.make_generic(
        tmp_path / "g",
        {"s1": {"subject": "x", "mesh": "m", "fps": 30, "frames": 5},
         "s2": {"subject": "y", "mesh": "m", "fps": 30, "frames": 5}},
        {"m": 200},
        splits={"train": ["s1"], "val": [], "test": ["s2"]},
    )
    ds = GenericDataset(tmp_path / "g")
    assert select_split(ds, "test").names == ["s2"]
    with pytest.raises(DataError, match="split 'val'"):
        select_split(ds, "val")
    proto_file = tmp_path / "proto.json"
    proto_file.write_text(json.dumps({"train": {"subjects": ["y"]}, "test": {"subjects": ["x"], "sentences": [1, 9]}}))
    proto = SplitProtocol.from_json(proto_file)
    assert select_split(ds, "train", proto).names == ["s2"]
    assert select_split(ds, "test", str(proto_file)).names == ["s1"]  # 's1' -> sentence number 1


def test_split_of_a_mixed_pool(tmp_path):
    fx.make_biwi6(tmp_path / "b", ["F1", "F8"], ["01"], frames=5)
    fx.make_multiface(tmp_path / "m", ["20171024"], ["a"], frames=5)
    pool = MixedPool([Biwi6(tmp_path / "b"), Multiface(tmp_path / "m")])
    train = select_split(pool, "train")
    assert train.names == ["biwi6/F1_01", "multiface/20171024_a"]
    assert select_split(pool, "test").names == ["biwi6/F8_01"]
