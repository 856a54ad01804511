"""The ScanTalk model: config, reference structure, forward/predict semantics, bad input, training, parity."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from scantalk.errors import (
    AudioError,
    ConfigError,
    MeshError,
    OperatorError,
    ScanTalkError,
)
from scantalk.frames import num_frames
from scantalk.nn.audio import AudioEncoderConfig
from scantalk.nn.scantalk import ScanTalk, ScanTalkConfig
from scantalk.nn.temporal import TEMPORAL_KINDS
from tests.support.audio import speechlike
from tests.support.models import (
    flame_ops_from_npz,
    randomize_last_layer,
    reference_num_frames,
    sphere_ops,
    sphere_surface,
    tiny_config,
)


@pytest.fixture(scope="module")
def tiny_model() -> ScanTalk:
    torch.manual_seed(0)
    m = ScanTalk(tiny_config())
    randomize_last_layer(m)
    return m.eval()


def test_config_json_round_trip_and_validation():
    cfg = tiny_config(temporal="gru", fps=25.0)
    again = ScanTalkConfig.from_json(cfg.to_json())
    assert again == cfg
    assert json.loads(cfg.to_json())["audio"]["kind"] == "hubert"
    d = ScanTalkConfig().to_dict()
    assert (d["latent"], d["width"], d["n_block"], d["mlp_hidden"], d["k_eig"], d["temporal"],
            d["temporal_layers"], d["eps_mode"]) == (32, 32, 4, [32, 32], 128, "lstm", 3, "reference")
    with pytest.raises(ConfigError, match="unknown"):
        ScanTalkConfig.from_dict({**d, "bogus": 1})
    with pytest.raises(ConfigError):
        ScanTalkConfig.from_json("{not json")
    for bad in ({"latent": 0}, {"temporal": "rnn"}, {"latent": 15}, {"eps_mode": "x"}, {"fps": -1.0},
                {"mlp_hidden": (0,)}):
        with pytest.raises(ConfigError):
            ScanTalkConfig(**bad)


def test_submodules_are_named_like_the_reference():
    m = ScanTalk(tiny_config(audio_kind="mel"))
    top = [n for n, _ in m.named_children()]
    assert top == ["audio_encoder", "encoder", "decoder", "audio_embedding", "lstm"]
    assert isinstance(m.lstm, torch.nn.LSTM)
    assert m.audio_embedding.in_features == m.audio_encoder.output_dim
    assert m.decoder.first_lin.in_features == 2 * m.config.latent
    assert float(m.decoder.last_lin.weight.detach().abs().sum()) == 0.0
    assert "temporal" in dict(ScanTalk(tiny_config(audio_kind="mel", temporal="gru")).named_children())


def test_untrained_model_returns_the_template_exactly(torch_sphere):
    verts, ops = torch_sphere
    m = ScanTalk(tiny_config(audio_kind="mel")).eval()
    out = m.predict(verts, speechlike(16000), ops, fps=30)
    assert out.shape == (num_frames(16000, 30), verts.shape[0], 3)
    assert torch.equal(out, verts[None].expand_as(out))


def test_forward_is_template_plus_geometry_first_decoder(tiny_model, torch_sphere):
    verts, ops = torch_sphere
    wav = speechlike(12000)
    with torch.no_grad():
        out = tiny_model(verts, wav, ops, 11)
        geom = tiny_model.encode_mesh(verts, ops)
        lat = tiny_model.encode_audio(wav[None], 11)[0]
        v = verts.shape[0]
        x = torch.cat([geom[None].expand(11, v, -1), lat[:, None].expand(11, v, -1)], -1)
        disp = tiny_model.decoder(x, ops)
    assert out.shape == (11, v, 3)
    torch.testing.assert_close(out, verts[None] + disp, rtol=1e-5, atol=1e-7)
    assert (out - verts).abs().max() > 1e-5  # it moves
    assert (out[0] - out[5]).abs().max() > 1e-7  # differently per frame


def test_decode_over_frames_equals_a_per_frame_loop(tiny_model, torch_sphere):
    verts, ops = torch_sphere
    with torch.no_grad():
        geom = tiny_model.encode_mesh(verts, ops)
        lat = torch.randn(9, 16, generator=torch.Generator().manual_seed(4))
        batched = tiny_model.decode(geom, lat, ops)
        loop = torch.cat([tiny_model.decode(geom, lat[t:t + 1], ops) for t in range(9)])
    assert float((batched - loop).abs().max() / loop.abs().max()) < 1e-5


def test_predict_frame_count_follows_fps(tiny_model, torch_sphere):
    verts, ops = torch_sphere
    wav = speechlike(32000)
    # the project's one rule: the animation lasts as long as the audio (2 s)
    assert tiny_model.predict(verts, wav, ops, fps=30).shape[0] == 60 == num_frames(32000, 30)
    assert tiny_model.predict(verts, wav, ops, fps=25).shape[0] == 50
    assert tiny_model.predict(verts, wav.numpy(), ops).shape[0] == 60  # numpy, default fps 30


def test_predict_accepts_surface_operators_and_restores_mode(torch_sphere):
    verts, _ = torch_sphere
    m = ScanTalk(tiny_config(audio_kind="mel"))
    m.train()
    out = m.predict(verts.numpy(), speechlike(8000), sphere_surface()[2], fps=30)
    assert out.shape[1:] == verts.shape and m.training


def test_silence_is_valid_and_finite(tiny_model, torch_sphere):
    verts, ops = torch_sphere
    out = tiny_model.predict(verts, torch.zeros(16000), ops)
    assert torch.isfinite(out).all()
    assert (out - verts).abs().max() < 0.05  # displacements stay small (metres)


def test_bad_input_raises_specific_errors(tiny_model, torch_sphere):
    verts, ops = torch_sphere
    wav = speechlike(16000)
    with pytest.raises(MeshError, match="at least 4"):
        tiny_model.predict(verts[:3], wav, ops)
    with pytest.raises(MeshError, match="operators"):
        tiny_model.predict(verts[:-1], wav, ops)
    with pytest.raises(MeshError, match="NaN"):
        bad = verts.clone()
        bad[0, 0] = float("nan")
        tiny_model.predict(bad, wav, ops)
    with pytest.raises(MeshError, match=r"\(V, 3\)"):
        tiny_model.predict(verts[:, :2], wav, ops)
    with pytest.raises(AudioError, match="short"):
        tiny_model.predict(verts, wav[:200], ops)
    with pytest.raises(AudioError, match="short"):
        tiny_model.predict(verts, wav[:500], ops, fps=10)  # 31 ms is under half a 10 fps frame
    with pytest.raises(AudioError, match="NaN"):
        w = wav.clone()
        w[100] = float("nan")
        tiny_model.predict(verts, w, ops)
    with pytest.raises(AudioError, match=r"\(N,\)"):
        tiny_model.predict(verts, torch.stack([wav, wav]), ops)
    with pytest.raises(AudioError):
        tiny_model(verts, wav, ops, 0)
    with pytest.raises(OperatorError, match="eigenpairs"):
        tiny_model.predict(verts, wav, sphere_ops(k_eig=16))
    with pytest.raises(OperatorError):
        tiny_model.predict(verts, wav, "not operators")
    with pytest.raises(ConfigError):
        tiny_model.audio_latent_from_features(torch.randn(1, 5, 7))
    assert issubclass(MeshError, ScanTalkError) and issubclass(AudioError, ScanTalkError)


@pytest.mark.parametrize("temporal", TEMPORAL_KINDS)
def test_every_temporal_option_trains(temporal, torch_sphere):
    """Frozen-feature training (audio_latent_from_features + decode): the loss goes down in a few steps."""
    verts, ops = torch_sphere
    torch.manual_seed(2)
    m = ScanTalk(tiny_config(audio_kind="mel", temporal=temporal))
    t = 8
    feats = torch.randn(1, t, m.audio_encoder.output_dim)
    phase = torch.linspace(0, 3.0, t)
    target = 0.02 * torch.sin(phase)[:, None, None] * torch.tensor([0.0, 1.0, 0.5]) * (verts[None, :, 1:2] > 0)
    params = [p for n, p in m.named_parameters() if not n.startswith("audio_encoder.")]
    opt = torch.optim.Adam(params, lr=1e-3)
    losses = []
    for _ in range(20):
        opt.zero_grad()
        geom = m.encode_mesh(verts, ops)
        lat = m.audio_latent_from_features(feats)[0]
        loss = (m.decode(geom, lat, ops) - target).square().mean()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert min(losses[-3:]) < 0.7 * losses[0], losses


def test_end_to_end_training_step_reaches_hubert_transformer_not_cnn(torch_sphere):
    verts, ops = torch_sphere
    torch.manual_seed(3)
    m = ScanTalk(tiny_config())
    randomize_last_layer(m)
    m.train()
    out = m(verts, speechlike(8000), ops, 6)
    out.square().mean().backward()
    grads = {n: p.grad for n, p in m.named_parameters()}
    assert grads["audio_encoder.encoder.layers.0.attention.q_proj.weight"] is not None
    assert grads["audio_encoder.feature_extractor.conv_layers.0.conv.weight"] is None  # frozen CNN (paper)
    assert grads["encoder.block_0.mlp.miniMLP_mlp_layer_000.weight"].abs().sum() > 0
    assert grads["lstm.weight_ih_l0"].abs().sum() > 0


# ------------------------------------------------------------------------------------------------
# reference structure and golden vectors (../shared/parity)


@pytest.mark.shared
def test_default_state_dict_keys_match_the_published_model(shared_file):
    from scantalk.nn.reference_keys import ours_to_reference

    lines = shared_file("parity/scantalk_default_keys.txt").read_text().strip().split("\n")
    ref = [(k, s) for k, s, _ in (line.split("\t") for line in lines)]
    with torch.device("meta"):
        m = ScanTalk(ScanTalkConfig())
    ours = [(k, str(tuple(v.shape))) for k, v in ours_to_reference(m.state_dict()).items()]
    assert ours == ref  # same names, shapes and order (317 keys)
    assert sum(v.numel() for v in m.state_dict().values()) == 94_477_251


def _small_model(shared_file) -> ScanTalk:
    from safetensors.torch import load_file

    from scantalk.nn.reference_keys import reference_to_ours

    conf = json.loads(shared_file("parity/scantalk_small_config.json").read_text())
    cfg = ScanTalkConfig(audio=AudioEncoderConfig(kind="hubert", hf_config=conf["hubert_config_overrides"],
                                                  normalize=False))
    m = ScanTalk(cfg)
    sd = reference_to_ours(load_file(str(shared_file("parity/scantalk_small.safetensors"))))
    m.load_state_dict(sd, strict=True)
    return m.eval()


def _rel(a, b) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.mark.shared
def test_scantalk_small_parity(shared_file):
    m = _small_model(shared_file)
    g = np.load(shared_file("parity/scantalk_small.npz"))
    ops = flame_ops_from_npz(shared_file("parity/operators_FLAME_sample.npz"))
    wav, tmpl = torch.from_numpy(g["audio_input"]), torch.from_numpy(g["template"])
    with torch.no_grad():
        for prefix, t in (("predict", 59), ("forward", 50), ("biwi", 49)):
            assert _rel(m.audio_encoder(wav[None], t)[0], g[f"{prefix}_hubert_last_hidden_state"]) < 1e-5, prefix
            assert _rel(m.encode_audio(wav[None], t)[0], g[f"{prefix}_lstm_latent"]) < 1e-5, prefix
        assert _rel(m.encode_mesh(tmpl, ops), g["geometry_descriptor"]) < 1e-5
        fwd = m(tmpl, wav, ops, 50)
        # the golden "predict" used the published frame rule int(n50 / 50 * fps) = 59 for 2 s at 30 fps
        pred = m(tmpl, wav, ops, reference_num_frames(wav.shape[0], 30))
    assert pred.shape == (59, 5023, 3)
    assert _rel(pred - tmpl, g["predict_decoder_out_disp"]) < 1e-5
    assert _rel(fwd - tmpl, g["forward_decoder_out_disp"]) < 1e-5
    assert reference_num_frames(wav.shape[0], 25) == 49  # the 25 fps (BIWI) length, checked on the audio path above


@pytest.mark.shared
def test_scantalk_small_decoder_parity_from_stored_features(shared_file):
    """The non-audio path on the stored HuBERT states: audio_embedding + BiLSTM + geometry-first decoder."""
    m = _small_model(shared_file)
    g = np.load(shared_file("parity/scantalk_small.npz"))
    ops = flame_ops_from_npz(shared_file("parity/operators_FLAME_sample.npz"))
    with torch.no_grad():
        for prefix in ("predict", "forward"):
            lat = m.audio_latent_from_features(torch.from_numpy(g[f"{prefix}_hubert_last_hidden_state"])[None])[0]
            assert _rel(lat, g[f"{prefix}_lstm_latent"]) < 1e-5
            disp = m.decode(torch.from_numpy(g["geometry_descriptor"]), lat, ops)
            assert _rel(disp, g[f"{prefix}_decoder_out_disp"]) < 1e-5
        lat = m.audio_latent_from_features(torch.from_numpy(g["biwi_hubert_last_hidden_state"])[None])[0]
        assert _rel(lat, g["biwi_lstm_latent"]) < 1e-5
