"""scantalk.geometry.face.pose_cache: a pose fit is computed once per mesh content, stored as JSON."""

from __future__ import annotations

import json

import numpy as np

from scantalk.geometry.align import estimate_alignment
from scantalk.geometry.face import pose_cache
from scantalk.geometry.face.pose import estimate_pose
from tests.geometry.test_align import _face_like


def _rotated(v: np.ndarray) -> np.ndarray:
    c, s = np.cos(0.7), np.sin(0.7)
    return v @ np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]).T


def test_a_hit_returns_the_stored_fit(tmp_path, monkeypatch):
    v, f = _face_like()
    v = _rotated(v)
    calls = []
    real = pose_cache.estimate_pose
    monkeypatch.setattr(pose_cache, "estimate_pose", lambda *a, **k: calls.append(1) or real(*a, **k))
    first = pose_cache.cached_pose(v, f, cache_dir=tmp_path)
    second = pose_cache.cached_pose(np.asfortranarray(v), f.astype(np.int32), cache_dir=tmp_path)  # same numbers
    assert len(calls) == 1 and len(list(tmp_path.glob("*.pose.json"))) == 1
    assert second.details.get("cache") == "hit" and "cache" not in first.details
    np.testing.assert_array_equal(second.rotation, first.rotation)  # JSON floats round-trip exactly
    np.testing.assert_array_equal(second.translation, first.translation)
    assert (second.scale, second.confidence, second.method) == (first.scale, first.confidence, first.method)
    direct = estimate_pose(v, f)
    np.testing.assert_allclose(direct.rotation, first.rotation, atol=1e-12)


def test_other_content_or_seed_is_another_entry_and_bad_entries_are_refitted(tmp_path, monkeypatch):
    v, f = _face_like()
    keys = {pose_cache.pose_key(v, f), pose_cache.pose_key(v + 1e-6, f), pose_cache.pose_key(v, f[::-1]),
            pose_cache.pose_key(v, f, seed=1), pose_cache.pose_key(v, None)}
    assert len(keys) == 5
    fit = pose_cache.cached_pose(v, f, cache_dir=tmp_path)
    entry = tmp_path / f"{pose_cache.pose_key(v, f)}.pose.json"
    data = json.loads(entry.read_text())
    for broken in ("{not json", json.dumps({**data, "key": "0" * 64}),
                   json.dumps({**data, "fit": {**data["fit"], "rotation": [[1.0, 0.0]]}})):
        entry.write_text(broken)
        again = pose_cache.cached_pose(v, f, cache_dir=tmp_path)
        assert "cache" not in again.details  # refitted ...
        np.testing.assert_allclose(again.rotation, fit.rotation, atol=1e-12)
        assert json.loads(entry.read_text())["key"] == data["key"]  # ... and rewritten


def test_an_unwritable_cache_still_returns_the_fit(tmp_path):
    v, f = _face_like()
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    fit = pose_cache.cached_pose(v, f, cache_dir=blocker / "poses")
    assert np.isfinite(fit.rotation).all() and fit.scale > 0


def test_alignment_uses_the_cache_only_when_asked(tmp_path, monkeypatch):
    monkeypatch.setenv("SCANTALK_CACHE_DIR", str(tmp_path))
    v, f = _face_like()
    v = _rotated(v)
    plain = estimate_alignment(v, f)
    assert not list(tmp_path.glob("*.pose.json"))
    cold = estimate_alignment(v, f, pose_cache=True)
    warm = estimate_alignment(v, f, pose_cache=True)
    assert len(list(tmp_path.glob("*.pose.json"))) == 1
    assert any("from the cache" in s for s in warm.steps) and not any("from the cache" in s for s in cold.steps)
    for res in (cold, warm):
        np.testing.assert_allclose(res.alignment.matrix(), plain.alignment.matrix(), atol=1e-12)
        assert res.method == plain.method and res.confident == plain.confident
