"""ScanTalkConfig.rest_latent: inference subtracts the decoded latent of silence, so that silence
leaves the face at the input; every engine (torch, numpy, the stream) subtracts the same thing."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from scantalk.errors import CheckpointError, ConfigError
from scantalk.geometry.cache import get_operators
from scantalk.nn import lite
from scantalk.nn.audio import AudioEncoderConfig
from scantalk.nn.checkpoint import load_model, save_checkpoint
from scantalk.nn.inference import predict_displacements, silence_latent
from scantalk.nn.scantalk import ScanTalk, ScanTalkConfig
from scantalk.pipeline import animate, prepare_face
from scantalk.stream import FaceStream
from tests.support.audio import voiced_tone

WHISPER = {"d_model": 32, "encoder_layers": 2, "encoder_attention_heads": 4, "encoder_ffn_dim": 64,
           "num_mel_bins": 80, "max_source_positions": 50}


@pytest.fixture(scope="module")
def models(tmp_path_factory, face):
    """The same random Whisper-config ScanTalk without and with its rest latent, saved; its operators."""
    torch.manual_seed(5)
    cfg = ScanTalkConfig(latent=8, width=8, n_block=2, mlp_hidden=(8, 8), k_eig=16, temporal_layers=2,
                         audio=AudioEncoderConfig(kind="whisper", hf_config=WHISPER, freeze="all"))
    plain = ScanTalk(cfg)
    with torch.no_grad():  # a decoder that moves the face, with a clear offset in silence
        plain.decoder.last_lin.weight.normal_(0, 2e-2)
        plain.decoder.last_lin.bias.normal_(0, 2e-3)
    plain.eval()
    rest = ScanTalk(cfg.replace(rest_latent=silence_latent(plain)))
    rest.load_state_dict(plain.state_dict())
    rest.eval()
    root = tmp_path_factory.mktemp("rest")
    ops = get_operators(face.vertices, face.faces, k_eig=16, method=cfg.operator_method, eps_mode=cfg.eps_mode)
    return plain, rest, save_checkpoint(plain, root / "plain"), save_checkpoint(rest, root / "rest"), ops


def test_config_validates_and_round_trips_the_rest_latent():
    cfg = ScanTalkConfig(latent=4, rest_latent=[0.5, -1, 2, 0])
    assert cfg.rest_latent == (0.5, -1.0, 2.0, 0.0)
    again = ScanTalkConfig.from_json(cfg.to_json())
    assert again == cfg and json.loads(cfg.to_json())["rest_latent"] == [0.5, -1.0, 2.0, 0.0]
    old = cfg.to_dict()
    del old["rest_latent"]  # checkpoints written before the field load without it
    assert ScanTalkConfig.from_dict(old).rest_latent == ()
    with pytest.raises(ConfigError, match="rest_latent must be empty or 4"):
        ScanTalkConfig(latent=4, rest_latent=(1.0, 2.0))
    with pytest.raises(ConfigError, match="finite"):
        ScanTalkConfig(latent=2, rest_latent=(1.0, float("nan")))
    with pytest.raises(ConfigError, match="list of numbers"):
        ScanTalkConfig(latent=2, rest_latent=("a", "b"))


def test_silence_stays_at_the_input_and_speech_is_shifted_by_the_rest(models, face):
    plain, rest, _, _, ops = models
    assert len(rest.config.rest_latent) == 8 and plain.training is False
    silence = np.zeros(16000 * 2, np.float32)
    without, _ = predict_displacements(plain, face.vertices, face.faces, silence, 30.0, operators=ops)
    with_rest, _ = predict_displacements(rest, face.vertices, face.faces, silence, 30.0, operators=ops)
    offset = float(np.linalg.norm(without, axis=2).mean())
    assert offset > 1e-4  # the uncorrected decoder moves the face in silence
    assert float(np.linalg.norm(with_rest, axis=2).mean()) < 0.2 * offset
    speech = voiced_tone(1.7)
    a, _ = predict_displacements(plain, face.vertices, face.faces, speech, 30.0, operators=ops)
    b, _ = predict_displacements(rest, face.vertices, face.faces, speech, 30.0, operators=ops)
    with torch.inference_mode():
        geometry = rest.encode_mesh(torch.as_tensor(face.vertices, dtype=torch.float32), rest.prepare_operators(ops))
        r = rest.rest_displacement(geometry, rest.prepare_operators(ops)).numpy()
        assert plain.rest_displacement(geometry, plain.prepare_operators(ops)) is None
        # forward (and predict) subtract it as well
        fwd = rest.predict(torch.as_tensor(face.vertices, dtype=torch.float32), torch.from_numpy(speech), ops).numpy()
    scale = float(np.abs(a).max())
    np.testing.assert_allclose(b, a - r[None], rtol=0, atol=1e-5 * scale)
    np.testing.assert_allclose(fwd - face.vertices[None], b, rtol=0, atol=1e-5 * scale)


def test_the_numpy_engine_and_the_stream_subtract_the_same_rest(models, face):
    _, rest, _, rest_dir, ops = models
    engine = lite.load_lite_model(rest_dir)
    assert engine is not None and engine.config.rest_latent == rest.config.rest_latent
    broken = json.loads((rest_dir / "config.json").read_text())
    broken["model"]["rest_latent"] = broken["model"]["rest_latent"][:3]
    bad_dir = rest_dir.parent / "broken_rest"
    bad_dir.mkdir(exist_ok=True)
    (bad_dir / "config.json").write_text(json.dumps(broken))
    (bad_dir / "model.safetensors").write_bytes((rest_dir / "model.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match="rest_latent must hold 8 finite numbers"):
        lite.load_lite_model(bad_dir)
    speech = voiced_tone(2.3)
    kw = {"window_s": 1.0, "overlap_s": 0.4, "context_s": 0.3}
    ref, _ = predict_displacements(rest, face.vertices, face.faces, speech, 30.0, operators=ops, **kw)
    got, _ = lite.predict_displacements(engine, face.vertices, ops, speech, 30.0, **kw)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-4 * float(np.abs(ref).max()))
    prepared = prepare_face(face)
    for blend in ("latent", "output"):
        offline = animate(prepared, (speech, 16000), model=rest_dir, engine="torch", blend=blend, **kw)
        st = FaceStream(prepared, rest_dir, window_s=1.0, lookahead_s=0.4, context_s=0.3, blend=blend)
        pieces = [st.feed(speech[i : i + 1600]) for i in range(0, speech.shape[0], 1600)]
        pieces.append(st.close())
        np.testing.assert_allclose(np.concatenate(pieces), offline.vertices, rtol=0, atol=1e-5)


def test_a_warm_start_drops_the_rest_latent_of_its_starting_weights(models, tmp_path):
    from scantalk.train.widen import check_init_architecture

    plain, rest, _, rest_dir, _ = models
    loaded = load_model(rest_dir)
    assert loaded.config.rest_latent == rest.config.rest_latent
    # a [model] section without the rest latent is the same architecture
    check_init_architecture(str(rest_dir), plain.config.to_dict(), loaded.config.to_dict())
    from scantalk.train.trainer import Trainer

    trainer = Trainer.__new__(Trainer)
    trainer.cfg = type("Cfg", (), {"init_from": str(rest_dir), "model": plain.config.to_dict()})()
    assert trainer._build_model().config.rest_latent == ()
