"""The README's main job: the embedded default model animates a procedural face from synthesised speech."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scantalk.assets import default_model_path
from scantalk.cli import main
from tests.support.audio import needs_espeak


def test_default_model_is_small_and_documented():
    path = default_model_path()
    doc = json.loads((path / "config.json").read_text())
    assert doc["audio_weights"] == "pretrained"  # Whisper comes from the installed package
    assert (path / "model.safetensors").stat().st_size < 5_000_000
    card = (path / "README.md").read_text()
    assert "Targets (issue 9)" in card and "LVE" in card and (path / "quality.json").is_file()


@pytest.mark.slow
@needs_espeak
def test_readme_main_job_head_then_animate_text_to_video(tmp_path):
    import av

    face = tmp_path / "face.ply"
    out = tmp_path / "talk.mp4"
    assert main(["head", str(face), "--overwrite"]) == 0
    assert main(["animate", str(face), "--text", "Put the big map back on the table, please.", "-o", str(out), "-q",
                 "--overwrite"]) == 0
    with av.open(str(out)) as container:
        kinds = {s.type for s in container.streams}
        assert {"video", "audio"} <= kinds
        assert container.duration / 1e6 > 1.0


@pytest.mark.slow
@needs_espeak
def test_default_model_opens_the_mouth_on_speech_and_not_on_silence(tmp_path):
    from scantalk.data.synthetic.head import procedural_head
    from scantalk.data.synthetic.rig import locate_mouth
    from scantalk.pipeline import animate

    face = procedural_head(seed=5, resolution=3000)
    mouth = locate_mouth(face)
    up, lo = mouth.centre_pair(face.vertices)
    speech = animate(face, text="Bob bought a large map. Papa opens the box.")
    gap = speech.vertices[:, up, 1] - speech.vertices[:, lo, 1]
    silent = animate(face, (np.zeros(32000, np.float32), 16000))
    gap_silent = silent.vertices[:, up, 1] - silent.vertices[:, lo, 1]
    # the measured opening on real speech and in silence is in the model card (quality.json)
    assert np.ptp(gap) > 0.5e-3  # the lips move on speech
    assert np.ptp(gap) > 2 * np.ptp(gap_silent)  # and much less on silence
