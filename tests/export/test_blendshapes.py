"""Blendshape solve: bounded, smoothed weights that reproduce an animation with a rig's shapes.

Core tests use the procedural ARKit-named rig on the procedural head
(:meth:`ArkitRig.procedural`), driven by espeak-ng phone timings, so the true weights are known.
"""

from __future__ import annotations

import csv

import numpy as np
import pytest

from scantalk.animation import Animation
from scantalk.data.synthetic.arkit import ArkitRig
from scantalk.data.synthetic.articulation import (
    num_frames_for_duration,
    phones_to_tracks,
    segments_from_phones,
)
from scantalk.data.synthetic.head import procedural_head
from scantalk.errors import ExportError
from scantalk.export.blendshapes import (
    ARKIT_NAMES,
    BlendshapeRig,
    read_blendshape_weights,
    read_gltf_rig,
    region_error,
    solve_blendshapes,
    write_blendshape_weights,
    write_gltf_rig,
)

FPS = 30.0
OPEN = {"AA", "AE", "AH", "AO"}
BILABIAL = {"PP"}
ROUNDED = {"UW", "OW", "WW", "UH"}


def frame_visemes(phones, num_frames: int, fps: float) -> np.ndarray:
    """The viseme under each frame time (``"sil"`` outside every segment)."""
    segs = segments_from_phones(phones)
    t = np.arange(num_frames) / fps
    out = np.full(num_frames, "sil", dtype=object)
    for s in segs:
        out[(t >= s.start) & (t < s.end)] = s.viseme
    return out


def viseme_means(weights: np.ndarray, names, visemes: np.ndarray) -> dict[str, dict[str, float]]:
    """Per class: mean jawOpen, mouthClose / jawOpen (lip closure against the jaw), jawOpen - mouthClose
    (the lips' opening in ARKit's convention: mouthClose closes the lips against an open jaw), mouthPucker."""
    w = {n: weights[:, names.index(n)] for n in ("jawOpen", "mouthClose", "mouthPucker")}
    closure = w["mouthClose"] / np.maximum(w["jawOpen"], 1e-3)
    out = {}
    for label, cls in (("open", OPEN), ("bilabial", BILABIAL), ("rounded", ROUNDED)):
        m = np.isin(visemes, list(cls))
        out[label] = {"frames": int(m.sum()), "jawOpen": float(w["jawOpen"][m].mean()),
                      "closure": float(np.clip(closure[m], 0, 1).mean()),
                      "lip_opening": float((w["jawOpen"][m] - w["mouthClose"][m]).mean()),
                      "mouthPucker": float(w["mouthPucker"][m].mean())}
    return out


@pytest.fixture(scope="module")
def procedural_case():
    from scantalk.data.tts import espeak_available, synthesize

    if not espeak_available():
        pytest.skip("needs espeak-ng")
    head = procedural_head(resolution=1500)
    ark = ArkitRig.procedural(head)
    utt = synthesize("Put the big map back on the table. Who knew you would go too?")
    phones = [(p.symbol, p.start, p.end) for p in utt.phones]
    t = num_frames_for_duration(utt.duration, FPS)
    tracks = phones_to_tracks(phones, t, FPS)
    rig = BlendshapeRig(ark.names, head.vertices, ark.deltas, head.faces, "procedural")
    return rig, ark.animate(tracks), ark.weights(tracks), frame_visemes(phones, t, FPS)


def test_solve_recovers_the_true_weights(procedural_case):
    rig, verts, truth, _ = procedural_case
    sol = solve_blendshapes(verts, rig, FPS)
    assert sol.weights.shape == truth.shape and sol.weights.dtype == np.float32
    assert sol.weights.min() >= 0.0 and sol.weights.max() <= 1.0
    assert sol.relative_error <= 0.05, sol.relative_error  # the rig is nearly linear
    for name in ("jawOpen", "mouthPucker", "mouthStretchLeft"):
        k = rig.names.index(name)
        assert np.corrcoef(sol.weights[:, k], truth[:, k])[0, 1] > 0.95, name
    assert np.abs(sol.weights - truth).mean() < 0.02


def test_weights_follow_the_phones(procedural_case):
    rig, verts, _, visemes = procedural_case
    sol = solve_blendshapes(verts, rig, FPS)
    m = viseme_means(sol.weights, rig.names, visemes)
    assert min(v["frames"] for v in m.values()) > 0
    assert m["open"]["jawOpen"] > 2 * m["bilabial"]["jawOpen"]
    assert m["bilabial"]["closure"] > m["open"]["closure"] + 0.3
    assert m["rounded"]["mouthPucker"] > 2 * m["open"]["mouthPucker"]


def test_smoothing_reduces_frame_to_frame_jitter(procedural_case):
    rig, verts, _, _ = procedural_case
    noisy = verts + np.random.default_rng(0).normal(0, 3e-4, verts.shape).astype(np.float32)
    rough = solve_blendshapes(noisy, rig, FPS, smoothness=0.0)
    smooth = solve_blendshapes(noisy, rig, FPS, smoothness=0.5)
    jitter = lambda w: float(np.abs(np.diff(w, axis=0)).mean())
    assert jitter(smooth.weights) < 0.7 * jitter(rough.weights)


def test_region_error_and_mouth_mask(procedural_case):
    rig, verts, truth, _ = procedural_case
    rec = rig.synthesize(truth)
    e = region_error(rec, verts, rig.neutral, np.arange(rig.neutral.shape[0]))
    assert e["motion_rms"] > 0 and e["relative"] < 0.05
    still = region_error(np.repeat(rig.neutral[None], len(verts), 0), verts, rig.neutral,
                         np.arange(rig.neutral.shape[0]))
    assert still["relative"] == pytest.approx(1.0)  # the static baseline explains nothing


def test_arkit_csv_layout_and_json(tmp_path, procedural_case):
    rig, verts, _, _ = procedural_case
    sol = solve_blendshapes(verts[:40], rig, FPS)
    res = write_blendshape_weights(tmp_path / "w.csv", sol)
    rows = list(csv.reader(res.path.read_text().splitlines()))
    assert rows[0][:4] == ["Timecode", "BlendShapeCount", "EyeBlinkLeft", "EyeLookDownLeft"]
    assert len(rows[0]) == 2 + 52 and rows[0][-1] == "TongueOut"
    assert len(rows) == 41 and rows[1][0] == "00:00:00:00.000" and rows[1][1] == "52"
    assert rows[31][0] == "00:00:01:00.000"  # frame 30 at 30 fps
    names, w, _ = read_blendshape_weights(res.path)
    assert names == ARKIT_NAMES
    for k, n in enumerate(rig.names):
        np.testing.assert_allclose(w[:, ARKIT_NAMES.index(n)], sol.weights[:, k], atol=1e-6)
    assert w[:, ARKIT_NAMES.index("eyeBlinkLeft")].max() == 0.0  # not in the rig: 0
    names_j, w_j, fps_j = read_blendshape_weights(write_blendshape_weights(tmp_path / "w.json", sol).path)
    assert names_j == rig.names and fps_j == FPS
    np.testing.assert_allclose(w_j, sol.weights, atol=1e-6)
    with pytest.raises(ExportError, match="already exists"):
        write_blendshape_weights(tmp_path / "w.csv", sol)


def test_csv_needs_arkit_names(tmp_path, procedural_case):
    rig, verts, _, _ = procedural_case
    own = BlendshapeRig(tuple(f"my_{n}" for n in rig.names), rig.neutral, rig.deltas, rig.faces)
    assert not own.is_arkit and rig.is_arkit
    sol = solve_blendshapes(verts[:10], own, FPS)
    with pytest.raises(ExportError, match="ARKit-named"):
        write_blendshape_weights(tmp_path / "w.csv", sol)
    with pytest.raises(ExportError, match=".csv .*or .json"):
        write_blendshape_weights(tmp_path / "w.txt", sol)


def test_gltf_rig_round_trip(tmp_path, procedural_case):
    rig, _, _, _ = procedural_case
    path = write_gltf_rig(tmp_path / "rig.glb", rig).path
    back = read_gltf_rig(path)
    assert back.names == rig.names and back.is_arkit
    np.testing.assert_allclose(back.neutral, rig.neutral, atol=1e-6)
    np.testing.assert_allclose(back.deltas, rig.deltas, atol=1e-6)
    np.testing.assert_array_equal(back.faces, rig.faces)


def test_bad_input(tmp_path, procedural_case):
    rig, verts, _, _ = procedural_case
    with pytest.raises(ExportError, match="vertices"):
        solve_blendshapes(verts[:, :-1], rig, FPS)
    bad = verts.copy()
    bad[3, 0, 0] = np.nan
    with pytest.raises(ExportError, match="NaN"):
        solve_blendshapes(bad, rig, FPS)
    with pytest.raises(ExportError, match="no shapes"):
        BlendshapeRig((), rig.neutral, np.zeros((0, *rig.neutral.shape)))
    from scantalk.export.gltf import write_gltf

    plain = write_gltf(tmp_path / "plain.glb", Animation.checked(verts[:1], rig.faces, FPS)).path  # no targets
    with pytest.raises(ExportError, match="no mesh with morph targets"):
        read_gltf_rig(plain)


@pytest.mark.slow
def test_cli_solve_blendshapes_from_a_gltf_rig(tmp_path, procedural_case):
    """`scantalk animate rig.glb --text ... -o weights.csv --solve-blendshapes`."""
    from scantalk.cli import main

    rig, _, _, _ = procedural_case
    glb = write_gltf_rig(tmp_path / "rig.glb", rig).path
    out = tmp_path / "weights.csv"
    assert main(["animate", str(glb), "--text", "Hello, map.", "-o", str(out),
                 "--solve-blendshapes", "-q"]) == 0
    names, w, _ = read_blendshape_weights(out)
    assert names == ARKIT_NAMES and w.shape[0] > 10
    jaw = w[:, ARKIT_NAMES.index("jawOpen")]
    assert 0.0 <= w.min() and w.max() <= 1.0 and jaw.max() > 0.05
    assert main(["animate", str(glb), "--text", "Hi.", "-o", str(tmp_path / "w.npz"),
                 "--solve-blendshapes"]) == 1  # weights are .csv or .json
