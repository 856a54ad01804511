"""Audio encoders: interface, ScanTalk's HuBERT forward (golden parity), loading, freezing, training."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from scantalk.errors import AudioError, CheckpointError, ConfigError, ScanTalkError
from scantalk.frames import num_frames
from scantalk.nn.audio import (
    KINDS,
    AudioEncoder,
    AudioEncoderConfig,
    HubertScanTalkEncoder,
    build_audio_encoder,
    cnn_output_length,
    extract_features,
    interpolate_frames,
    log_mel_spectrogram,
    mel_filter_bank,
    normalize_waveform,
)
from tests.support.audio import harmonic_speech
from tests.support.models import reference_num_frames

SSL_TINY = {
    "hidden_size": 32,
    "num_hidden_layers": 1,
    "num_attention_heads": 2,
    "intermediate_size": 64,
    "conv_dim": [16] * 7,
    "num_conv_pos_embeddings": 16,
    "num_conv_pos_embedding_groups": 2,
}
TINY_HF = {
    "hubert": SSL_TINY,
    "wav2vec2": SSL_TINY,
    "wavlm": {**SSL_TINY, "num_buckets": 32, "max_bucket_distance": 100},
    # max_source_positions 50 -> 1 s Whisper windows, so multi-window audio stays cheap
    "whisper": {"d_model": 32, "encoder_layers": 1, "encoder_attention_heads": 2, "encoder_ffn_dim": 64,
                "max_source_positions": 50, "decoder_layers": 1, "decoder_attention_heads": 2, "decoder_ffn_dim": 64},
    "mel": {},
}


def tiny_config(kind: str, **changes) -> AudioEncoderConfig:
    return AudioEncoderConfig(kind=kind, hf_config=TINY_HF[kind], mel_dim=24, **changes)


# ---------------------------------------------------------------------------------------------
# config


def test_config_json_roundtrip_and_validation():
    cfg = AudioEncoderConfig(kind="hubert", pretrained="some/dir", hf_config={"conv_dim": (8,) * 7}, freeze="none",
                             normalize=False, dropout=0.2)
    d = json.loads(json.dumps(cfg.to_dict()))
    back = AudioEncoderConfig.from_dict(d)
    assert back == cfg
    assert back.hf_config == {"conv_dim": [8] * 7}
    assert hash(back) == hash(cfg)
    assert AudioEncoderConfig(kind="whisper").resolved_normalize is False
    assert AudioEncoderConfig(kind="hubert").resolved_normalize is True
    assert AudioEncoderConfig.paper_default().pretrained == "facebook/hubert-base-ls960"
    for bad in ({"kind": "lstm"}, {"freeze": "some"}, {"dropout": 1.5}, {"mask_time_length": 0},
                {"kind": "mel", "pretrained": "x"}, {"kind": "mel", "hf_config": {"a": 1}},
                {"hf_config": {"x": object()}}, {"normalize": "yes"}):
        with pytest.raises(ConfigError):
            AudioEncoderConfig(**bad)
    with pytest.raises(ConfigError, match="unknown"):
        AudioEncoderConfig.from_dict({"kind": "hubert", "colour": 1})


def test_frame_rules_reference_and_ours():
    assert cnn_output_length(32000) == 99  # the golden vectors' n50
    assert reference_num_frames(32000, 30) == 59
    assert reference_num_frames(32000, 25) == 49
    # ours: the animation lasts as long as the audio
    assert num_frames(32000, 30) == 60 and num_frames(32000, 25) == 50 and num_frames(32000, 60) == 120
    assert num_frames(16000 + 250, 30) == 30 and num_frames(16000 + 300, 30) == 31
    assert cnn_output_length(400) == 1 and cnn_output_length(399) == 0
    # the CNN length agrees with what the HuBERT CNN really outputs
    enc = build_audio_encoder(tiny_config("hubert"))
    for n in (400, 401, 719, 720, 16000, 16321):
        assert enc.frame_features(torch.zeros(1, n)).shape[-1] == cnn_output_length(n)
    with pytest.raises(AudioError, match="too short"):
        num_frames(399, 30)
    with pytest.raises(AudioError):
        num_frames(400, 5)  # 25 ms is less than half a 5 fps frame
    with pytest.raises(ConfigError):
        num_frames(32000, 0)


def test_normalize_waveform_matches_wav2vec2_feature_extractor():
    from transformers import Wav2Vec2FeatureExtractor

    x = harmonic_speech(20000, seed=3)[0].numpy() * 3 + 0.2
    fe = Wav2Vec2FeatureExtractor(do_normalize=True, return_attention_mask=False)
    ref = fe(x, sampling_rate=16000, return_tensors="np").input_values[0]
    ours = normalize_waveform(x)
    assert ours.dtype == np.float32
    np.testing.assert_allclose(ours, ref, atol=2e-6)
    np.testing.assert_allclose(normalize_waveform(torch.from_numpy(x)).numpy(), ref, atol=2e-5)
    silent = normalize_waveform(np.zeros(1000, np.float32))
    assert np.all(silent == 0)


def test_interpolate_frames_align_corners_recipe():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 5, 99, generator=g)
    y = interpolate_frames(x, 59)
    # README recipe (float32): src = j (L-1)/(T-1), linear between floor and floor+1
    src = np.float32(98) / np.float32(58) * np.arange(59, dtype=np.float32)
    i0 = np.trunc(src).astype(int)
    i1 = np.minimum(i0 + 1, 98)
    w1 = np.clip(src - i0.astype(np.float32), 0, 1)[None, None]
    ref = (np.float32(1) - w1) * x.numpy()[..., i0] + w1 * x.numpy()[..., i1]
    np.testing.assert_allclose(y.numpy(), ref, rtol=0, atol=1e-6)
    assert torch.equal(y[..., 0], x[..., 0]) and torch.allclose(y[..., -1], x[..., -1])
    assert interpolate_frames(x, 99) is x


def test_mel_filter_bank_and_log_mel_match_whisper_feature_extractor():
    from transformers import WhisperFeatureExtractor
    from transformers.audio_utils import mel_filter_bank as hf_mel

    ref_fb = hf_mel(num_frequency_bins=201, num_mel_filters=80, min_frequency=0.0, max_frequency=8000.0,
                    sampling_rate=16000, norm="slaney", mel_scale="slaney").T
    np.testing.assert_allclose(mel_filter_bank(), ref_fb, atol=1e-7)
    x = harmonic_speech(24000, seed=1)
    padded = torch.nn.functional.pad(x, (0, 480000 - x.shape[1]))
    ours = log_mel_spectrogram(padded)
    ref = WhisperFeatureExtractor(feature_size=80)(x[0].numpy(), sampling_rate=16000, return_tensors="np").input_features
    assert ours.shape == ref.shape == (1, 80, 3000)
    np.testing.assert_allclose(ours.numpy(), ref, atol=1e-4)
    assert np.isfinite(log_mel_spectrogram(torch.zeros(1, 4000)).numpy()).all()


# ---------------------------------------------------------------------------------------------
# every kind: shapes, bad input, silence, training


@pytest.mark.parametrize("kind", KINDS)
def test_forward_shapes_any_fps(kind):
    torch.manual_seed(0)
    enc = build_audio_encoder(tiny_config(kind)).eval()
    assert isinstance(enc, AudioEncoder)
    x = harmonic_speech(int(16000 * 1.3), batch=2)
    for fps in (25, 30, 60):
        t = reference_num_frames(x.shape[1], fps)
        y = enc(x, t)
        assert y.shape == (2, t, enc.output_dim)
        assert y.dtype == torch.float32 and torch.isfinite(y).all()
    assert enc(x, 1).shape == (2, 1, enc.output_dim)
    # the two batch items differ, and a batch gives the same rows as single items
    y = enc(x, 33)
    assert not torch.allclose(y[0], y[1])
    torch.testing.assert_close(enc(x[1:], 33)[0], y[1], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("kind", KINDS)
def test_bad_input_raises_audio_error(kind):
    enc = build_audio_encoder(tiny_config(kind)).eval()
    good = harmonic_speech(8000)
    cases = [
        (torch.zeros(1, 399), 5, "shorter than one frame"),
        (good[0], 5, "shape"),
        (good[None], 5, "shape"),
        ((good * 32768).to(torch.int16), 5, "floating point"),
        (good, 0, "num_frames"),
        (good, 2.5, "num_frames"),
    ]
    nan = good.clone()
    nan[0, 100] = float("nan")
    inf = good.clone()
    inf[0, 7] = float("inf")
    cases += [(nan, 5, "NaN"), (inf, 5, "NaN or infinite")]
    for wav, frames, msg in cases:
        with pytest.raises(AudioError, match=msg):
            enc(wav, frames)
    assert issubclass(AudioError, ScanTalkError)


@pytest.mark.parametrize("kind", KINDS)
def test_silence_gives_finite_features(kind):
    enc = build_audio_encoder(tiny_config(kind)).eval()
    y = enc(torch.zeros(1, 16000), 30)
    assert torch.isfinite(y).all()
    # a numpy input and a float64 input are accepted and cast
    y2 = enc(np.zeros((1, 16000), np.float64), 30)
    torch.testing.assert_close(y, y2)


@pytest.mark.parametrize("kind", KINDS)
def test_a_few_training_steps_reduce_a_tiny_loss(kind):
    torch.manual_seed(1)
    enc = build_audio_encoder(tiny_config(kind, freeze="cnn"))
    head = torch.nn.Linear(enc.output_dim, 3)
    params = [p for p in enc.parameters() if p.requires_grad] + list(head.parameters())
    opt = torch.optim.Adam(params, lr=3e-3)
    x = harmonic_speech(16000, batch=2, seed=5)
    t = reference_num_frames(x.shape[1], 30)
    target = torch.sin(torch.linspace(0, 6, t))[None, :, None].repeat(2, 1, 3) * torch.tensor([1.0, -0.5, 0.25])
    enc.train()
    losses = []
    for _ in range(25):
        opt.zero_grad()
        loss = torch.nn.functional.mse_loss(head(enc(x, t)), target)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-3:]) < 0.7 * losses[0], losses
    # the encoder itself received gradients (not only the head)
    trained = [p for p in enc.parameters() if p.requires_grad]
    assert trained and any(p.grad is not None and p.grad.abs().sum() > 0 for p in trained)


# ---------------------------------------------------------------------------------------------
# freezing, train/eval behaviour, extract_features


def test_hubert_freeze_cnn_excludes_exactly_the_feature_extractor():
    enc = build_audio_encoder(tiny_config("hubert", freeze="cnn"))
    names = {n for n, _ in enc.named_parameters()}
    trainable = {n for n, p in enc.named_parameters() if p.requires_grad}
    cnn = {n for n in names if n.startswith("feature_extractor.")}
    assert cnn and trainable == names - cnn
    assert "feature_projection.projection.weight" in trainable
    assert "encoder.pos_conv_embed.conv.parametrizations.weight.original0" in trainable
    none = build_audio_encoder(tiny_config("hubert", freeze="none"))
    assert all(p.requires_grad for p in none.parameters())


@pytest.mark.parametrize("kind", KINDS)
def test_freeze_all_has_no_trainable_parameters_and_stays_in_eval(kind):
    enc = build_audio_encoder(tiny_config(kind, freeze="all"))
    assert not any(p.requires_grad for p in enc.parameters())
    parent = torch.nn.Sequential(enc)
    parent.train()
    assert not enc.training and not any(m.training for m in enc.modules())
    x = harmonic_speech(8000)
    torch.testing.assert_close(enc(x, 12), enc(x, 12))


def test_whisper_freeze_cnn_freezes_conv_front_end():
    enc = build_audio_encoder(tiny_config("whisper", freeze="cnn"))
    frozen = {n for n, p in enc.named_parameters() if not p.requires_grad}
    assert frozen == {"conv1.weight", "conv1.bias", "conv2.weight", "conv2.bias", "embed_positions.weight"}


def test_spec_augment_and_dropout_only_in_training():
    x = harmonic_speech(16000)
    torch.manual_seed(0)
    enc = build_audio_encoder(tiny_config("hubert", dropout=0.0, layerdrop=0.0, mask_time_prob=0.5))
    enc.eval()
    ref = enc(x, 50)
    torch.testing.assert_close(enc(x, 50), ref)  # eval is deterministic
    enc.train()
    np.random.seed(0)
    masked = enc(x, 50)
    assert (masked - ref).abs().max() > 1e-3  # SpecAugment changed some frames
    # with masking off (and no dropout), train mode equals eval mode
    enc2 = build_audio_encoder(tiny_config("hubert", dropout=0.0, layerdrop=0.0, mask_time_prob=0.0))
    enc2.load_state_dict(enc.state_dict(), strict=False)
    enc2.train()
    y_train = enc2(x, 50)
    enc2.eval()
    torch.testing.assert_close(y_train, enc2(x, 50))
    # sequences shorter than the mask length are not masked (transformers would raise)
    enc.train()
    assert enc(x, 5).shape == (1, 5, 32)


def test_extract_features_is_eval_no_grad_and_restores_mode():
    enc = build_audio_encoder(tiny_config("hubert"))
    enc.train()
    x = harmonic_speech(12000)
    feats = extract_features(enc, x[0].numpy(), 20)
    assert enc.training
    assert feats.shape == (1, 20, 32) and not feats.requires_grad
    enc.eval()
    torch.testing.assert_close(feats, enc(x, 20))


# ---------------------------------------------------------------------------------------------
# loading


@pytest.mark.parametrize("kind", ["hubert", "wav2vec2", "wavlm"])
def test_pretrained_from_a_local_directory(kind, tmp_path):
    from transformers import (
        HubertConfig,
        HubertModel,
        Wav2Vec2Config,
        Wav2Vec2Model,
        WavLMConfig,
        WavLMModel,
    )

    cls = {"hubert": (HubertConfig, HubertModel), "wav2vec2": (Wav2Vec2Config, Wav2Vec2Model),
           "wavlm": (WavLMConfig, WavLMModel)}[kind]
    torch.manual_seed(7)
    plain = cls[1](cls[0](**TINY_HF[kind]))  # a plain transformers model, as a user would save it
    plain.save_pretrained(tmp_path / "plain")
    enc = build_audio_encoder(AudioEncoderConfig(kind=kind, pretrained=str(tmp_path / "plain")))
    theirs = plain.state_dict()
    ours = enc.state_dict()
    assert set(ours) == set(theirs)
    for k, v in theirs.items():
        torch.testing.assert_close(ours[k], v, rtol=0, atol=0)
    assert enc.training and not any(p.requires_grad for p in enc.feature_extractor.parameters())
    assert any(p.requires_grad for p in enc.encoder.parameters())
    # our own save_pretrained output loads too, with the same features
    enc.eval()
    enc.save_pretrained(tmp_path / "ours")
    again = build_audio_encoder(AudioEncoderConfig(kind=kind, pretrained=str(tmp_path / "ours"))).eval()
    x = harmonic_speech(9000)
    torch.testing.assert_close(again(x, 17), enc(x, 17))


@pytest.mark.parametrize("kind", KINDS)
def test_architecture_config_rebuilds_offline(kind):
    torch.manual_seed(2)
    enc = build_audio_encoder(tiny_config(kind)).eval()
    arch = enc.architecture_config()
    assert arch.pretrained is None
    arch = AudioEncoderConfig.from_dict(json.loads(json.dumps(arch.to_dict())))
    rebuilt = build_audio_encoder(arch).eval()
    rebuilt.load_state_dict(enc.state_dict(), strict=True)
    x = harmonic_speech(8000)
    torch.testing.assert_close(rebuilt(x, 13), enc(x, 13))


def test_hub_id_without_internet_is_a_clear_checkpoint_error(monkeypatch):
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    with pytest.raises(CheckpointError, match="local directory|pass it as pretrained") as info:
        build_audio_encoder(AudioEncoderConfig(kind="hubert", pretrained="scantalk-tests/no-such-model"))
    assert "no-such-model" in str(info.value) and "download" in str(info.value)
    with pytest.raises(CheckpointError, match="not found"):
        build_audio_encoder(AudioEncoderConfig(kind="wavlm", pretrained="/no/such/dir"))


def test_local_directory_that_does_not_fit_names_the_directory(tmp_path):
    from transformers import HubertConfig, HubertModel

    HubertModel(HubertConfig(**SSL_TINY)).save_pretrained(tmp_path)
    (tmp_path / "model.safetensors").write_bytes(b"truncated")
    with pytest.raises(CheckpointError, match=str(tmp_path)):
        build_audio_encoder(AudioEncoderConfig(kind="hubert", pretrained=str(tmp_path)))
    (tmp_path / "file.txt").write_text("x")
    with pytest.raises(CheckpointError, match="must be a directory"):
        build_audio_encoder(AudioEncoderConfig(kind="hubert", pretrained=str(tmp_path / "file.txt")))


def test_default_hubert_architecture_is_hubert_base():
    from transformers import HubertConfig

    cfg = AudioEncoderConfig(kind="hubert")
    hf = HubertConfig(**cfg.hf_config)
    assert (hf.hidden_size, hf.num_hidden_layers, tuple(hf.conv_dim)) == (768, 12, (512,) * 7)
    assert tuple(hf.conv_kernel) == (10, 3, 3, 3, 3, 2, 2) and tuple(hf.conv_stride) == (5, 2, 2, 2, 2, 2, 2)


# ---------------------------------------------------------------------------------------------
# golden parity with the published ScanTalk (../shared/parity)


def _reference_keys(path) -> dict[str, tuple[int, ...]]:
    out = {}
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        key, shape, _ = line.split("\t")
        if key.startswith("audio_encoder."):
            key = key[len("audio_encoder."):]
            key = key.replace("conv.weight_g", "conv.parametrizations.weight.original0")
            key = key.replace("conv.weight_v", "conv.parametrizations.weight.original1")
            out[key] = tuple(json.loads(shape.replace("(", "[").replace(")", "]").replace(",]", "]")))
    return out


@pytest.fixture(scope="module")
def golden_small(shared_file):
    shared_path = shared_file
    cfg = json.loads(shared_path("parity/scantalk_small_config.json").read_text())
    npz = np.load(shared_path("parity/scantalk_small.npz"))
    from safetensors.numpy import load_file

    tensors = load_file(str(shared_path("parity/scantalk_small.safetensors")))
    state = {}
    for k, v in tensors.items():
        if k.startswith("audio_encoder."):
            k = k[len("audio_encoder."):]
            k = k.replace("conv.weight_g", "conv.parametrizations.weight.original0")
            k = k.replace("conv.weight_v", "conv.parametrizations.weight.original1")
            state[k] = torch.from_numpy(v)
    enc = build_audio_encoder(AudioEncoderConfig(kind="hubert", hf_config=cfg["hubert_config_overrides"],
                                                 normalize=False))
    enc.load_state_dict(state, strict=True)
    enc.eval()
    return enc, npz


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


def test_hubert_small_state_dict_keys_parity(shared_file):
    ref = _reference_keys(shared_file("parity/scantalk_small_keys.txt"))
    cfg = json.loads(shared_file("parity/scantalk_small_config.json").read_text())
    enc = build_audio_encoder(AudioEncoderConfig(kind="hubert", hf_config=cfg["hubert_config_overrides"]))
    ours = {k: tuple(v.shape) for k, v in enc.state_dict().items()}
    assert ours == ref


def test_hubert_base_state_dict_keys_parity(shared_file):
    ref = _reference_keys(shared_file("parity/scantalk_default_keys.txt"))
    with torch.device("meta"):  # shapes only: no 95M-parameter initialisation
        enc = build_audio_encoder(AudioEncoderConfig(kind="hubert"))
    assert isinstance(enc, HubertScanTalkEncoder)
    ours = {k: tuple(v.shape) for k, v in enc.state_dict().items()}
    assert len(ref) == 211 and ours == ref


#: Relative tolerance for float32 library kernels (oneDNN convolutions, SGEMM) against the golden
#: vectors: their summation order depends on the CPU and thread count (measured up to 1.1e-6).
KERNEL_RTOL = 1e-5


def test_hubert_predict_parity_intermediates(golden_small):
    enc, z = golden_small
    x = torch.from_numpy(z["audio_input"])[None]
    with torch.no_grad():
        cnn = enc.frame_features(x)
        assert _rel(cnn[0].T.numpy(), z["predict_cnn_features"]) < KERNEL_RTOL
        t = reference_num_frames(x.shape[1], 30)
        assert t == 59
        interp = interpolate_frames(cnn, t)
        assert _rel(interp[0].T.numpy(), z["predict_cnn_features_interp"]) < KERNEL_RTOL
        proj = enc.feature_projection(interp.transpose(1, 2))
        assert _rel(proj[0].numpy(), z["predict_feature_projection_out"]) < KERNEL_RTOL
        hidden = enc(x, t)
    assert hidden.shape == (1, 59, 64)
    assert _rel(hidden[0].numpy(), z["predict_hubert_last_hidden_state"]) < 1e-5


def test_hubert_forward_parity_50_frames(golden_small):
    enc, z = golden_small
    x = torch.from_numpy(z["audio_input"])[None]
    with torch.no_grad():
        cnn = enc.frame_features(x)
        assert _rel(cnn[0].T.numpy(), z["forward_cnn_features"]) < KERNEL_RTOL
        assert _rel(interpolate_frames(cnn, 50)[0].T.numpy(), z["forward_cnn_features_interp"]) < KERNEL_RTOL
        proj = enc.feature_projection(interpolate_frames(cnn, 50).transpose(1, 2))
        assert _rel(proj[0].numpy(), z["forward_feature_projection_out"]) < KERNEL_RTOL
        hidden = enc(x, 50)
    assert _rel(hidden[0].numpy(), z["forward_hubert_last_hidden_state"]) < 1e-5


def test_hubert_biwi_25fps_parity(golden_small):
    enc, z = golden_small
    x = torch.from_numpy(z["audio_input"])[None]
    t = reference_num_frames(x.shape[1], 25)
    assert t == 49
    hidden = extract_features(enc, x, t)
    assert _rel(hidden[0].numpy(), z["biwi_hubert_last_hidden_state"]) < 1e-5


def test_hubert_parity_from_raw_audio_with_normalisation(golden_small):
    """Raw audio through the encoder's own normalisation gives the same hidden states."""
    enc, z = golden_small
    raw_cfg = AudioEncoderConfig(kind="hubert", hf_config=dict(enc.audio_config.hf_config), normalize=True)
    enc2 = build_audio_encoder(raw_cfg).eval()
    enc2.load_state_dict(enc.state_dict())
    hidden = extract_features(enc2, torch.from_numpy(z["audio_raw"])[None], 59)
    assert _rel(hidden[0].numpy(), z["predict_hubert_last_hidden_state"]) < 1e-5
