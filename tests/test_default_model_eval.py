"""scripts/default_model_eval.procedural: the sealed-mouth test families beside the slit ones."""

from __future__ import annotations

import numpy as np
import pytest

from scantalk.data import tts as speech
from tests.support.datasets import small_procedural_synth
from tests.support.models import moving_mel_model
from tests.support.scripts import load_script

pytestmark = pytest.mark.skipif(not speech.espeak_available(), reason="needs espeak-ng")


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory):
    root = small_procedural_synth(tmp_path_factory.mktemp("synth"))
    ev = load_script("scripts/default_model_eval.py")
    return ev.procedural(moving_mel_model().eval(), root, log=lambda *_: None)


def test_every_seen_family_is_also_scored_with_its_mouth_sealed(evaluation):
    seen, unseen = evaluation["test_seen_topology"], evaluation["test_unseen_topology"]
    assert seen and set(unseen) >= {f"{fam}/sealed" for fam in seen}
    for fam, row in seen.items():
        sealed = unseen[f"{fam}/sealed"]
        assert sealed["sequences"] == row["sequences"] and sealed["frames"] == row["frames"]
        # the same faces and ground truth: the audio-independent static baseline is identical ...
        assert sealed["static"] == row["static"]
        # ... and the model, which sees another topology, is not
        assert sealed["model"]["lve_mm2"] != row["model"]["lve_mm2"]
        assert np.isfinite(sealed["gap_std_ratio"])
