"""scripts/default_model_eval.procedural: the sealed-mouth test families beside the slit ones."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scantalk.data import tts as speech
from tests.support.scripts import load_script

pytestmark = pytest.mark.skipif(not speech.espeak_available(), reason="needs espeak-ng")


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory):
    from scantalk.data.synthetic.generate import SynthConfig, write_dataset
    from scantalk.nn.audio import AudioEncoderConfig
    from scantalk.nn.scantalk import ScanTalk, ScanTalkConfig

    root = tmp_path_factory.mktemp("synth")
    write_dataset(SynthConfig(out=root, sequences=8, seed=0, identities=("procedural",), procedural_count=4,
                              procedural_resolution=(1200, 1600), unseen_topologies=False, progress=False))
    torch.manual_seed(0)
    model = ScanTalk(ScanTalkConfig(latent=8, width=8, n_block=1, mlp_hidden=(8,), k_eig=16, temporal_layers=1,
                                    audio=AudioEncoderConfig(kind="mel", mel_dim=16)))
    with torch.no_grad():  # a decoder that moves the face
        model.decoder.last_lin.weight.normal_(0, 2e-2)
    ev = load_script("scripts/default_model_eval.py")
    return ev.procedural(model.eval(), root, log=lambda *_: None)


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
