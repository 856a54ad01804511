"""scripts/lve_ceiling.py: what the phones determine, and what the mesh decoder can draw, on a small synth set."""

from __future__ import annotations

import numpy as np
import pytest

from scantalk.data import tts as speech
from tests.support.datasets import small_procedural_synth
from tests.support.models import moving_mel_model
from tests.support.scripts import load_script

pytestmark = pytest.mark.skipif(not speech.espeak_available(), reason="needs espeak-ng")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from scantalk.nn.checkpoint import save_checkpoint

    root = small_procedural_synth(tmp_path_factory.mktemp("synth"))
    model_dir = save_checkpoint(moving_mel_model(), tmp_path_factory.mktemp("model") / "m")
    return load_script("scripts/lve_ceiling.py"), root, model_dir


def test_the_true_phones_in_a_neutral_style_come_close_to_the_truth(setup):
    lc, root, _ = setup
    fams = lc.phones_neutral_style(root, None)
    assert set(fams) == {"procedural"} and fams["procedural"]["sequences"] >= 1
    g = fams["procedural"]
    # the style (gains, lead, jitter, coarticulation) is all that differs from the ground truth's rig input
    assert 0.0 < g["phones_neutral_style"] < 0.5 * g["static"]


def test_the_best_latent_fits_better_than_the_speech_path_and_fitting_the_weights_better_still(setup):
    lc, root, model_dir = setup
    fixed = lc.decoder_best_latent(model_dir, root, 40)["procedural"]
    assert fixed["frames"] == lc.WINDOW.stop - lc.WINDOW.start
    assert np.isfinite([fixed["static"], fixed["model"], fixed["decoder_best_latent"]]).all()
    assert fixed["decoder_best_latent"] < fixed["model"]
    fitted = lc.decoder_best_latent(model_dir, root, 40, train_weights=True)["procedural"]
    assert fitted["decoder_best_latent"] < fixed["decoder_best_latent"]
    again = lc.decoder_best_latent(model_dir, root, 40)["procedural"]  # fitting the weights left the saved model alone
    assert again["model"] == pytest.approx(fixed["model"])
