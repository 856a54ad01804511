"""`scantalk synth`: the generic-layout dataset it writes, its determinism, and reading it back."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from scantalk.data import tts as speech
from scantalk.data.synthetic.generate import SynthConfig, write_dataset

pytestmark = pytest.mark.skipif(not speech.espeak_available(), reason="needs espeak-ng")


def _cfg(out: Path, seed: int = 0, **kw) -> SynthConfig:
    base = dict(sequences=3, seed=seed, identities=("procedural",), procedural_count=3,
                procedural_resolution=(1200, 1800), unseen_topologies=False, progress=False)
    base.update(kw)
    return SynthConfig(out=out, **base)


def _check_layout(root: Path) -> list[str]:
    """Our own minimal check of docs/interfaces.md's generic layout; returns the sequence names."""
    desc = json.loads((root / "dataset.json").read_text())
    assert desc["format"] == "scantalk-generic" and desc["version"] == 1 and desc["name"]
    names = sorted(p.name for p in (root / "sequences").iterdir())
    listed = [n for s in ("train", "val", "test") for n in desc["splits"][s]]
    assert sorted(listed) == names
    import soundfile

    from scantalk.geometry.io import read_mesh

    for n in names:
        meta = json.loads((root / "sequences" / n / "meta.json").read_text())
        for key in ("subject", "neutral", "fps", "audio", "vertices", "topology", "phonemes", "voice", "sentence"):
            assert key in meta, key
        neutral = read_mesh(root / meta["neutral"])
        v = np.load(root / "sequences" / n / meta["vertices"])
        assert v.dtype == np.float32 and v.ndim == 3 and v.shape[1:] == (neutral.num_vertices, 3)
        info = soundfile.info(str(root / "sequences" / n / meta["audio"]))
        assert info.samplerate == 16000 and info.channels == 1
        assert abs(info.duration * meta["fps"] - v.shape[0]) <= 1.0
        # sequences start and end at rest (padded silence) and move in between
        assert np.abs(v[0] - neutral.vertices).max() < 2e-4
        assert np.linalg.norm(v - neutral.vertices[None], axis=-1).max() > 0.004
        times = [p["start"] for p in meta["phonemes"]]
        assert times == sorted(times) and times[-1] <= info.duration
    return names


def test_same_seed_gives_identical_bytes_and_another_seed_differs(tmp_path):
    a = write_dataset(_cfg(tmp_path / "a"))
    write_dataset(_cfg(tmp_path / "b"))
    write_dataset(_cfg(tmp_path / "c", seed=1))
    names = _check_layout(tmp_path / "a")
    assert len(names) == 3 and set(a["splits"]) >= {"train", "val", "test"}
    assert names == sorted(p.name for p in (tmp_path / "b" / "sequences").iterdir())
    for n in names:
        for f in ("vertices.npy", "audio.wav", "meta.json"):
            assert (tmp_path / "a" / "sequences" / n / f).read_bytes() == (tmp_path / "b" / "sequences" / n / f).read_bytes()
    other = sorted((tmp_path / "c" / "sequences").iterdir())
    va = np.load(tmp_path / "a" / "sequences" / names[0] / "vertices.npy")
    vc = np.load(other[0] / "vertices.npy")
    assert va.shape != vc.shape or not np.array_equal(va, vc)


def test_benchmark_split_holds_out_voices_sentences_identities_and_topologies(tmp_path):
    root = tmp_path / "bench"
    summary = write_dataset(_cfg(root, sequences=10, procedural_count=6, unseen_topologies=True))
    splits = summary["splits"]
    metas = {n: json.loads((root / "sequences" / n / "meta.json").read_text())
             for s in ("train", "val", "test") for n in splits[s]}
    train = [metas[n] for n in splits["train"]]
    test = [metas[n] for n in splits["test"]]
    assert train and test
    assert not {m["voice"]["name"] for m in train} & {m["voice"]["name"] for m in test}
    assert not {m["sentence"] for m in train} & {m["sentence"] for m in test}
    assert not {m["subject"] for m in train} & {m["subject"] for m in test}
    idents = summary["identities"]
    unseen = [k for k, v in idents.items() if v.get("split_detail") == "test_unseen_topology"]
    assert any(idents[k]["base"] for k in unseen)  # decimated, with transferred ground truth
    assert all(idents[k]["split"] == "test" for k in unseen)
    assert set(splits.get("test_unseen_topology", [])) <= set(splits["test"])
    _check_layout(root)


def test_generic_reader_reads_the_output(tmp_path):
    from scantalk.data.datasets import GenericDataset

    write_dataset(_cfg(tmp_path / "d"))
    ds = GenericDataset(tmp_path / "d")
    assert len(ds) == 3 and ds.validate() == []
    seq = ds[0]
    assert seq.vertices.shape[1:] == seq.template.shape and seq.audio.dtype == np.float32
    assert seq.fps == 30.0 and seq.faces.shape[1] == 3
    assert set(ds.splits) >= {"train", "val", "test"}


def test_real_audio_alignments_drive_the_rig(tmp_path, shared_file):
    folder = shared_file("data/audio")
    root = tmp_path / "real"
    summary = write_dataset(_cfg(root, sequences=0, real_audio=folder, real_audio_identities=1))
    names = summary["splits"]["real_audio"]
    assert len(names) == len(list((folder / "alignments").glob("*.tsv")))  # one per aligned clip
    meta = json.loads((root / "sequences" / names[0] / "meta.json").read_text())
    assert meta["phoneme_alphabet"] == "arpabet"
    v = np.load(root / "sequences" / names[0] / "vertices.npy")
    assert np.ptp(v[:, :, 1], axis=0).max() > 0.004


def test_cli_synth_writes_a_dataset(tmp_path):
    from scantalk.cli import main

    rc = main(["synth", "--out", str(tmp_path / "cli"), "--sequences", "2", "--seed", "3", "--identities",
               "procedural", "--procedural", "3", "--split", "none", "--quiet"])
    assert rc == 0
    assert len(_check_layout(tmp_path / "cli")) == 2
    assert main(["synth", "--out", str(tmp_path / "bad"), "--identities", "nope", "--quiet"]) == 1


@pytest.mark.slow
def test_scantalk_train_reads_the_synthetic_dataset(tmp_path):
    from scantalk.cli import main

    repo = Path(__file__).resolve().parents[2]
    config = repo / "configs" / "synthetic_whisper.toml"
    if not config.is_file():
        pytest.skip("configs/synthetic_whisper.toml not present")
    write_dataset(_cfg(tmp_path / "ds", sequences=4))
    text = config.read_text().replace('root = "../data/synthetic"', f'root = "{(tmp_path / "ds").as_posix()}"')
    assert str(tmp_path / "ds") in text
    (tmp_path / "cfg.toml").write_text(text)
    rc = main(["train", str(tmp_path / "cfg.toml"), "--out", str(tmp_path / "run"), "--max-steps", "2",
               "--epochs", "1", "--no-progress", "--quiet"])
    assert rc == 0
    assert (tmp_path / "run" / "checkpoints" / "last").exists()
