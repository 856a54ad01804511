"""LVE / MVE / FDD: hand-checkable cases, a slow obviously-correct reference, and the golden vectors."""

from __future__ import annotations

import numpy as np
import pytest

from scantalk.errors import DataError
from scantalk.evaluate import compute_metrics


def _loop_reference(preds, gts, tmpls, lips, upper):
    """A slow, literal transcription of parity/README.md §5 (loops over frames and vertices)."""
    lve_frames, dists, fdds = [], [], []
    for p, g, tm in zip(preds, gts, tmpls):
        t = min(len(p), len(g))
        for f in range(t):
            lve_frames.append(max(float(np.sum((g[f, v] - p[f, v]) ** 2)) for v in lips))
            for v in range(p.shape[1]):
                dists.append(float(np.linalg.norm(g[f, v] - p[f, v])))
        sg = [np.std([np.sum((g[f, v] - tm[v]) ** 2) for f in range(t)]) for v in upper]
        sp = [np.std([np.sum((p[f, v] - tm[v]) ** 2) for f in range(t)]) for v in upper]
        fdds.append(np.mean(sg) - np.mean(sp))
    return np.mean(lve_frames), np.mean(dists), np.mean(fdds), np.mean(np.abs(fdds)), len(lve_frames)


def _random_case(seed=0, v=40):
    rng = np.random.default_rng(seed)
    tmpl = rng.normal(0, 0.05, (v, 3))
    lens = [(7, 9), (5, 4), (6, 6)]
    preds = [tmpl + rng.normal(0, 1e-3, (a, v, 3)) for a, _ in lens]
    gts = [tmpl + rng.normal(0, 1e-3, (b, v, 3)) for _, b in lens]
    return preds, gts, [tmpl] * 3, np.array([1, 5, 9, 30]), np.arange(10, 25)


def test_matches_a_literal_loop_reference():
    preds, gts, tmpls, lips, upper = _random_case()
    m = compute_metrics(preds, gts, tmpls, lips, upper)
    lve, mve, fdd, abs_fdd, frames = _loop_reference(preds, gts, tmpls, lips, upper)
    assert m["frames"] == frames == 7 + 4 + 6 and m["sequences"] == 3
    for key, ref in (("lve", lve), ("mve", mve), ("fdd", fdd), ("abs_fdd", abs_fdd)):
        assert m[key] == pytest.approx(ref, rel=1e-12), key


def test_hand_checkable_values_and_mm_variants():
    tmpl = np.zeros((4, 3))
    gt = np.zeros((2, 4, 3))
    pred = np.zeros((3, 4, 3))  # longer: truncated to 2 frames
    pred[:, 0, 0] = 0.002  # lip vertex 0 off by 2 mm in every frame
    m = compute_metrics([pred], [gt], tmpl, np.array([0, 1]), np.array([2, 3]))
    assert m["frames"] == 2
    assert m["lve"] == pytest.approx(4e-6)  # squared metres
    assert m["lve_mm2"] == pytest.approx(4.0) and m["lve_rms_mm"] == pytest.approx(2.0)
    assert m["lve_paper"] == pytest.approx(0.4)  # "x1e-5 mm" column
    assert m["mve"] == pytest.approx(0.002 / 4) and m["mve_mm"] == pytest.approx(0.5)
    assert m["fdd"] == 0.0 and m["per_sequence"][0]["pred_frames"] == 3


def test_fdd_is_signed_gt_minus_prediction():
    tmpl = np.zeros((3, 3))
    t = np.arange(10)[:, None]
    gt = np.zeros((10, 3, 3))
    gt[:, :, 1] = 0.01 * np.sin(t)  # the ground truth moves the upper face, the prediction does not
    still = np.zeros_like(gt)
    assert compute_metrics([still], [gt], tmpl, [0], [1, 2])["fdd"] > 0
    m = compute_metrics([gt], [still], tmpl, [0], [1, 2])
    assert m["fdd"] < 0 and m["abs_fdd"] == pytest.approx(-m["fdd"])


def test_mixed_topologies_with_per_sequence_masks():
    a = _random_case(1, v=30)
    b = _random_case(2, v=50)
    m = compute_metrics(a[0][:1] + b[0][:1], a[1][:1] + b[1][:1], [a[2][0], b[2][0]],
                        [np.array([1, 2]), np.array([40, 41])], [np.arange(5), np.arange(20, 30)])
    ref = _loop_reference(a[0][:1] + b[0][:1], a[1][:1] + b[1][:1], [a[2][0], b[2][0]], [1, 2], range(5))
    assert m["frames"] == ref[4]


def test_bad_inputs_raise_data_error():
    preds, gts, tmpls, lips, upper = _random_case()
    with pytest.raises(DataError, match="outside"):
        compute_metrics(preds, gts, tmpls, np.array([0, 40]), upper)
    with pytest.raises(DataError, match="2 predictions but 3"):
        compute_metrics(preds[:2], gts, tmpls, lips, upper)
    bad = [p.copy() for p in preds]
    bad[1][0, 0, 0] = np.nan
    with pytest.raises(DataError, match="seq_001.*NaN"):
        compute_metrics(bad, gts, tmpls, lips, upper)
    with pytest.raises(DataError, match="vertices"):
        compute_metrics([np.zeros((3, 41, 3))], gts[:1], tmpls[:1], lips, upper)


def _golden(shared_file):
    d = np.load(shared_file("parity/metrics_golden.npz"))
    preds = [d[f"pred_{i}"] for i in range(3)]
    gts = [d[f"gt_{i}"] for i in range(3)]
    tmpls = [d["templates"][d["seq_subject"][i]] for i in range(3)]
    return d, preds, gts, tmpls


@pytest.mark.shared
def test_parity_metrics_golden_float64(shared_file):
    d, preds, gts, tmpls = _golden(shared_file)
    names = [str(s) for s in d["sentences"]]
    m = compute_metrics(preds, gts, tmpls, d["lip_idx"], d["upper_idx"], names=names)
    assert m["frames"] == int(d["ref_f64_n_frames"]) == 26 and m["sequences"] == 3
    for key, ref in (("mve", "MVE"), ("lve", "LVE"), ("fdd", "FDD"), ("abs_fdd", "ABS_FDD")):
        assert m[key] == pytest.approx(float(d[f"ref_f64_{ref}"]), rel=1e-12, abs=0), key
    # per-frame maxima and per-sequence FDD in the reference's (os.listdir) order
    order = [names.index(str(s)) for s in d["ref_f64_sequence_order"]]
    starts = np.cumsum([0] + [s["frames"] for s in m["per_sequence"]])
    ours = np.concatenate([np.asarray(m["lve_per_frame"])[starts[k]:starts[k + 1]] for k in order])
    np.testing.assert_allclose(ours, d["ref_f64_LVE_per_frame"], rtol=1e-12)
    np.testing.assert_allclose([m["per_sequence"][k]["fdd"] for k in order], d["ref_f64_FDD_per_sequence"],
                               rtol=1e-12)
    assert m["mve_paper"] == pytest.approx(0.7012847, rel=1e-6)


@pytest.mark.shared
def test_parity_metrics_golden_float32(shared_file):
    d, preds, gts, tmpls = _golden(shared_file)
    m = compute_metrics(preds, gts, tmpls, d["lip_idx"], d["upper_idx"])
    for key, ref in (("mve", "MVE"), ("lve", "LVE"), ("fdd", "FDD"), ("abs_fdd", "ABS_FDD")):
        assert m[key] == pytest.approx(float(d[f"ref_f32_{ref}"]), rel=2e-6), key
