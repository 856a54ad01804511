"""scripts/lve_ceiling.py: what the phones determine, and what the mesh decoder can draw, on a small synth set."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scantalk.data import tts as speech
from tests.support.scripts import load_script

pytestmark = pytest.mark.skipif(not speech.espeak_available(), reason="needs espeak-ng")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from scantalk.data.synthetic.generate import SynthConfig, write_dataset
    from scantalk.nn.audio import AudioEncoderConfig
    from scantalk.nn.checkpoint import save_checkpoint
    from scantalk.nn.scantalk import ScanTalk, ScanTalkConfig

    root = tmp_path_factory.mktemp("synth")
    write_dataset(SynthConfig(out=root, sequences=8, seed=0, identities=("procedural",), procedural_count=4,
                              procedural_resolution=(1200, 1600), unseen_topologies=False, progress=False))
    torch.manual_seed(0)
    model = ScanTalk(ScanTalkConfig(latent=8, width=8, n_block=1, mlp_hidden=(8,), k_eig=16, temporal_layers=1,
                                    audio=AudioEncoderConfig(kind="mel", mel_dim=16)))
    with torch.no_grad():  # a decoder whose latent moves the face
        model.decoder.last_lin.weight.normal_(0, 2e-2)
    model_dir = save_checkpoint(model, tmp_path_factory.mktemp("model") / "m")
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
