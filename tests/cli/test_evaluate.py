"""``scantalk evaluate`` end to end through ``scantalk.cli.main``."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from scantalk.cli import build_parser, main
from scantalk.data.datasets import GenericDataset, VocasetFaceFormer
from scantalk.data.splits import select_split
from scantalk.evaluate import compute_metrics
from tests.support import datasets as fx
from tests.support.meshes import synthetic_face


def _face_dataset(root, with_mouth=True):
    v, f, _ = synthetic_face(with_mouth)
    seqs = {
        "s1": {"subject": "ann", "mesh": "face", "fps": 30, "frames": 12},
        "s2": {"subject": "ann", "mesh": "face", "fps": 30, "frames": 9},
        "s3": {"subject": "ben", "mesh": "face", "fps": 25, "frames": 10},
    }
    fx.make_generic(root, seqs, {"face": len(v)}, splits={"train": ["s1"], "val": [], "test": ["s2", "s3"]},
                    mesh_data={"face": (v, f)})
    return GenericDataset(root)


def _write_predictions(ds, out, noise=5e-4, seed=0, extra_frames=2):
    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    preds = {}
    for seq in ds:
        gt = seq.vertices
        pred = np.concatenate([gt, gt[-1:].repeat(extra_frames, 0)]) + rng.normal(0, noise, (gt.shape[0] + extra_frames,) + gt.shape[1:])
        preds[seq.name] = pred.astype(np.float32)
        np.save(out / f"{seq.name}.npy", preds[seq.name])
    return preds


def test_predictions_dir_report_matches_compute_metrics(tmp_path, capsys):
    ds = _face_dataset(tmp_path / "data")
    test = select_split(ds, "test")
    preds = _write_predictions(test, tmp_path / "preds")
    np.save(tmp_path / "lips.npy", np.arange(100, 200))
    np.save(tmp_path / "upper.npy", np.arange(2000, 3000))
    rc = main(["evaluate", "--predictions", str(tmp_path / "preds"), "--data", str(tmp_path / "data"),
               "--lip-mask", str(tmp_path / "lips.npy"), "--upper-mask", str(tmp_path / "upper.npy"),
               "--json", str(tmp_path / "r.json"), "--csv", str(tmp_path / "r.csv")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "LVE" in out and "lips.npy" in out and "upper.npy" in out and "2 sequences" in out
    report = json.loads((tmp_path / "r.json").read_text())
    seqs = list(test)
    ref = compute_metrics([preds[s.name] for s in seqs], [s.vertices for s in seqs], [s.template for s in seqs],
                          np.arange(100, 200), np.arange(2000, 3000))
    for key in ("lve", "mve", "fdd", "abs_fdd", "lve_mm2", "mve_mm", "frames"):
        assert report["metrics"][key] == pytest.approx(ref[key], rel=1e-12), key
    assert report["metrics"]["frames"] == 9 + 10  # predictions truncated to the ground truth
    (masks,) = report["masks"].values()
    assert masks["lip_mask"].endswith("lips.npy") and masks["derived"] is False
    rows = list(csv.DictReader(open(tmp_path / "r.csv")))
    assert [r["name"] for r in rows] == ["s2", "s3"]
    assert float(rows[1]["lve"]) == pytest.approx(ref["per_sequence"][1]["lve"], rel=1e-9)
    assert rows[0]["lip_mask"].endswith("lips.npy")


def test_derived_masks_are_named_as_derived(tmp_path, capsys):
    ds = _face_dataset(tmp_path / "data")
    _write_predictions(ds, tmp_path / "preds")
    rc = main(["evaluate", "--predictions", str(tmp_path / "preds"), "--data", str(tmp_path / "data"),
               "--split", "all", "--json", str(tmp_path / "r.json")])
    assert rc == 0
    assert "derived automatically" in capsys.readouterr().out
    report = json.loads((tmp_path / "r.json").read_text())
    (masks,) = report["masks"].values()
    assert masks["derived"] is True and masks["lip_mask"] == "derived:mouth-loop"
    assert report["metrics"]["sequences"] == 3


def test_missing_prediction_is_an_error_or_a_reported_skip(tmp_path, capsys):
    ds = _face_dataset(tmp_path / "data")
    _write_predictions(select_split(ds, "test"), tmp_path / "preds")
    (tmp_path / "preds" / "s3.npy").unlink()
    args = ["evaluate", "--predictions", str(tmp_path / "preds"), "--data", str(tmp_path / "data")]
    assert main(args) == 1
    assert "s3.npy" in capsys.readouterr().err
    assert main(args + ["--allow-missing", "--json", str(tmp_path / "r.json")]) == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["metrics"]["sequences"] == 1
    assert any(s["name"] == "s3" and "no prediction" in s["reason"] for s in report["skipped"])


def test_wrong_shapes_and_bad_masks_fail_cleanly(tmp_path, capsys):
    ds = _face_dataset(tmp_path / "data")
    _write_predictions(select_split(ds, "test"), tmp_path / "preds")
    np.save(tmp_path / "preds" / "s2.npy", np.zeros((5, 10, 3), np.float32))
    assert main(["evaluate", "--predictions", str(tmp_path / "preds"), "--data", str(tmp_path / "data")]) == 1
    assert "s2.npy" in capsys.readouterr().err
    _write_predictions(select_split(ds, "test"), tmp_path / "preds")
    np.save(tmp_path / "bad.npy", np.array([0, 10**6]))
    assert main(["evaluate", "--predictions", str(tmp_path / "preds"), "--data", str(tmp_path / "data"),
                 "--lip-mask", str(tmp_path / "bad.npy")]) == 1
    assert "another topology" in capsys.readouterr().err
    assert main(["evaluate", "--predictions", str(tmp_path / "preds"), "--data", str(tmp_path / "data"),
                 "--split", "val"]) == 1
    assert "split 'val'" in capsys.readouterr().err


def test_vocaset_30fps_predictions_against_60fps_storage_and_saved_predictions(tmp_path, capsys):
    subjects = ["FaceTalk_170728_03272_TA", "FaceTalk_170809_00138_TA"]
    fx.make_vocaset_faceformer(tmp_path / "voca", subjects, [21, 22], frames60=12)
    test = select_split(VocasetFaceFormer(tmp_path / "voca"), "test")
    (tmp_path / "preds").mkdir()
    for seq in test:  # perfect 30 fps predictions
        np.save(tmp_path / "preds" / f"{seq.name}.npy", seq.vertices.reshape(seq.num_frames, -1))
    rc = main(["evaluate", "--predictions", str(tmp_path / "preds"), "--data", str(tmp_path / "voca"),
               "--format", "vocaset", "--protocol", "faceformer", "--save-predictions", str(tmp_path / "saved"),
               "--json", str(tmp_path / "r.json"), "--quiet"])
    assert rc == 0 and capsys.readouterr().out == ""
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["metrics"]["frames"] == 2 * 6  # 12 stored frames at 60 fps -> 6 at 30 fps
    assert report["metrics"]["lve"] == 0.0 and report["metrics"]["mve"] == 0.0
    saved = sorted(p.name for p in (tmp_path / "saved").iterdir())
    assert saved == ["FaceTalk_170809_00138_TA_sentence21.npy", "FaceTalk_170809_00138_TA_sentence22.npy"]
    assert np.load(tmp_path / "saved" / saved[0]).shape == (6, 5023, 3)


def test_help_documents_every_option():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command").choices["evaluate"]
    text = sub.format_help()
    for action in sub._actions:
        for opt in action.option_strings:
            assert opt in text
        assert action.help, action.dest
    for opt in ("--predictions", "--model", "--data", "--format", "--split", "--lip-mask", "--upper-mask", "--json",
                "--csv", "--save-predictions", "--protocol", "--faces-mesh"):
        assert opt in text


def test_evaluate_dataset_api_on_a_mixed_pool_with_a_callable_predictor(tmp_path):
    from scantalk.data.datasets import Biwi6, MixedPool
    from scantalk.evaluate.runner import PredictionFolder, evaluate_dataset

    face = _face_dataset(tmp_path / "gen")
    fx.make_biwi6(tmp_path / "biwi", ["F1", "F2"], ["01"], frames=8)
    pool = MixedPool([face, Biwi6(tmp_path / "biwi")])
    report = evaluate_dataset(pool, lambda seq: seq.vertices + 1e-3, save_predictions=tmp_path / "saved")
    m = report["metrics"]
    assert m["sequences"] == 5 and m["mve"] == pytest.approx(np.sqrt(3) * 1e-3, rel=1e-5)
    assert m["lve"] == pytest.approx(3e-6, rel=1e-4) and m["abs_fdd"] >= abs(m["fdd"])
    # the two BIWI subjects share a connectivity: one derived region set, reported for both neutrals
    assert len(report["masks"]) == 3
    biwi = [v for k, v in report["masks"].items() if k.startswith("biwi6/")]
    assert biwi[0] == biwi[1]
    assert (tmp_path / "saved" / "biwi6" / "F2_01.npy").is_file()
    # what was saved evaluates to the same numbers
    again = evaluate_dataset(pool, PredictionFolder(tmp_path / "saved"))
    assert again["metrics"]["lve"] == pytest.approx(m["lve"], rel=1e-6)


@pytest.mark.slow
def test_model_checkpoint_is_run_on_the_split(tmp_path, capsys):
    import torch

    from scantalk.nn.audio import AudioEncoderConfig
    from scantalk.nn.checkpoint import save_checkpoint
    from scantalk.nn.scantalk import ScanTalk, ScanTalkConfig

    torch.manual_seed(0)
    cfg = ScanTalkConfig(latent=8, width=8, n_block=1, mlp_hidden=(8,), k_eig=16, temporal="none",
                         audio=AudioEncoderConfig(kind="mel", mel_dim=16))
    save_checkpoint(ScanTalk(cfg), tmp_path / "ckpt", None)
    _face_dataset(tmp_path / "data", with_mouth=False)  # no unreferenced slit vertices
    rc = main(["evaluate", "--model", str(tmp_path / "ckpt"), "--data", str(tmp_path / "data"),
               "--save-predictions", str(tmp_path / "saved"), "--json", str(tmp_path / "r.json")])
    assert rc == 0, capsys.readouterr().err
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["metrics"]["sequences"] == 2 and np.isfinite(report["metrics"]["lve"])
    saved = np.load(tmp_path / "saved" / "s3.npy")
    assert saved.shape[1:] == (61 * 61, 3) and abs(saved.shape[0] - 10) <= 1  # 0.4 s at 25 fps
