"""The default model's card and README block are generated from the committed quality.json, and
state every target of issue 9 as met or missed by the numbers."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from scantalk.assets import default_model_path
from tests.support.scripts import load_script

ROOT = Path(__file__).resolve().parents[1]


def _card_module():
    return load_script("scripts/default_model_card.py")


@pytest.fixture(scope="module")
def quality() -> dict:
    path = default_model_path() / "quality.json"
    assert path.is_file(), "quality.json must be committed beside the default model"
    assert path.stat().st_size < 200_000
    return json.loads(path.read_text())


def test_card_and_readme_are_generated_from_quality_json(quality):
    card = _card_module()
    cfg = json.loads((default_model_path() / "config.json").read_text())
    assert (default_model_path() / "README.md").read_text() == card.card_markdown(quality, cfg)
    readme = (ROOT / "README.md").read_text()
    block = readme[readme.index(card.README_START): readme.index(card.README_END) + len(card.README_END)]
    assert block == card.readme_section(quality, cfg)
    assert (default_model_path() / "training_curve.png").stat().st_size < 200_000


def test_every_target_is_stated_met_or_missed_by_the_numbers(quality):
    card = _card_module()
    text = (default_model_path() / "README.md").read_text()
    rs = quality["real_speech"]
    # recompute a few verdicts independently of the card module
    p = rs["FLAME_sample"]["pooled"]["model"]
    expected = {
        "FLAME_sample: open-vowel opening": p["opening_mm"] >= 3.0,
        "FLAME_sample: p/b/m closure": p["closure"] >= 0.8 and p["closure"] - p["closure_chance"] >= 0.2,
        "FLAME_sample: r_speech": p["r_speech"] >= 0.45 and p["r_speech"] - p["r_speech_chance"] >= 0.3,
        "FLAME_sample_remeshed: open-vowel opening": rs["FLAME_sample_remeshed"]["pooled"]["model"]["opening_mm"] >= 2.5,
        "checkpoint size": quality["model"]["checkpoint_mb"] <= 5.0,
    }
    fams = {**quality["procedural"]["test_seen_topology"], **quality["procedural"]["test_unseen_topology"]}
    expected["procedural: MVE below the static face"] = all(r["model"]["mve_mm"] < r["static"]["mve_mm"] for r in fams.values())
    expected["procedural: LVE / best audio-independent baseline"] = all(
        r["model"]["lve_mm2"] <= 0.5 * min(r[b]["lve_mm2"] for b in ("static", "time_mean", "mismatched_audio"))
        for r in fams.values())
    expected["stillness: mean displacement in silence"] = all(
        r["stillness"]["silence_mean_mm_max"] < 0.2 for r in rs.values())
    rows = [line for line in text.splitlines() if line.startswith("| ") and ("**met**" in line or "**missed**" in line)]
    names = [t["name"] for t in card.targets(quality)]
    assert len(rows) == len(names) >= 12
    for prefix, met in expected.items():
        row = next(r for r in rows if r.startswith(f"| {prefix}"))
        assert ("**met**" in row) == met, row
    n_met = sum(t["met"] for t in card.targets(quality))
    assert f"{n_met} of the {len(names)} targets are met." in text
    for t in card.targets(quality):
        if not t["met"]:
            assert t["gap"] and t["gap"] in text  # a missed target says by how much


def test_quality_numbers_are_finite_where_they_are_reported(quality):
    for mesh, r in quality["real_speech"].items():
        for k, p in r["pooled"].items():
            assert p["clips"] == 0 or math.isfinite(p["r_speech"]), (mesh, k)
    assert quality["training"]["steps"] > 0 and quality["speed"]["load_average"]


def test_candidate_comparison_states_the_cards_verdicts(quality, tmp_path):
    """scripts/compare_model_quality.py reports each target as the card does; the committed
    experiment holds every target for each candidate."""
    s = load_script("scripts/compare_model_quality.py").summarise(quality)
    card = _card_module()
    assert [(t["name"], t["met"]) for t in s["targets"]] == [(t["name"], t["met"]) for t in card.targets(quality)]
    assert s["targets_met"] == sum(t["met"] for t in card.targets(quality))
    fam = next(iter(quality["procedural"]["test_seen_topology"]))
    assert s["families"][fam]["lve_mm2"] == quality["procedural"]["test_seen_topology"][fam]["model"]["lve_mm2"]
    experiment = json.loads((ROOT / "docs" / "experiments" / "second_synth_draw_quality.json").read_text())
    for cand in experiment["candidates"].values():
        assert [t["name"] for t in cand["targets"]] == [t["name"] for t in s["targets"]]
        assert cand["targets_met"] == sum(t["met"] for t in cand["targets"])


def test_the_sealed_face_sentence_follows_the_numbers_and_the_cuts():
    card = _card_module()

    def fam(gap: float, cut: int | None = None) -> dict:
        return {"gap_std_ratio": gap, "sequences": 6, **({} if cut is None else {"cut_open": cut})}

    q = {"procedural": {"test_seen_topology": {"biwi6": fam(0.6), "vocaset": fam(0.7)},
                        "test_unseen_topology": {"biwi6/sealed": fam(0.4, 6), "vocaset/sealed": fam(0.8, 2)}}}
    text = card._sealed_sentence(q)
    assert "falls on 1 of 2 families" in text and "biwi6 0.60 -> 0.40" in text
    assert "cut the face open on 8 of those 12 sequences" in text
    # an older quality.json without the cut counts keeps the general sentence
    q["procedural"]["test_unseen_topology"] = {"biwi6/sealed": fam(0.4), "vocaset/sealed": fam(0.5)}
    text = card._sealed_sentence(q)
    assert "spread falls (" in text and "only where it finds a level lip contact line" in text
    assert "Every training face has a mouth slit" in text
    # a model trained partly on sealed-and-cut faces says so instead
    q["training"] = {"sealed_share": 0.25}
    text = card._sealed_sentence(q)
    assert "25 % of the training sequences are on faces sealed and cut open again" in text
    assert "Every training face" not in text


def test_the_lve_ceiling_sentence_follows_its_numbers():
    card = _card_module()

    def ceiling(best_latent: float) -> dict:
        return {"lve_ceiling": {
            "decoder_window_frames": [12, 36],
            "phones_neutral_style": {"vocaset": {"static": 20.0, "phones_neutral_style": 1.0}},
            "decoder_best_latent": {"vocaset": {"static": 20.0, "model": 18.0, "decoder_best_latent": best_latent},
                                    "biwi6": {"static": 30.0, "model": 27.0, "decoder_best_latent": 9.0}}}}

    bounded = card._ceiling_sentence(ceiling(16.0))
    assert "0.05-0.05x" in bounded and "0.30-0.80x" in bounded and "the model 0.90-0.90x" in bounded
    assert "on vocaset even the best latent stays above" in bounded and "biwi6 even" not in bounded
    reachable = card._ceiling_sentence(ceiling(8.0))  # the decoder can reach the target: no verdict
    assert "bound the LVE" not in reachable and reachable.endswith(".")
    assert card._ceiling_sentence({}) == ""
