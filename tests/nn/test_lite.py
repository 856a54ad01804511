"""scantalk.nn.lite: the numpy engine computes what the torch model computes, without importing torch."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from scantalk.data.synthetic.head import procedural_head
from scantalk.errors import CheckpointError, ConfigError
from scantalk.geometry.cache import get_operators
from scantalk.nn import lite
from scantalk.nn.audio import AudioEncoderConfig
from scantalk.nn.checkpoint import save_checkpoint
from scantalk.nn.inference import predict_displacements
from scantalk.nn.lite.audio import (
    LiteBiLSTM,
    LiteWhisperEncoder,
    interpolate_frames,
    log_mel,
)
from scantalk.nn.scantalk import ScanTalk, ScanTalkConfig

WHISPER = {"d_model": 32, "encoder_layers": 2, "encoder_attention_heads": 4, "encoder_ffn_dim": 64,
           "num_mel_bins": 80, "max_source_positions": 50}


def _speech(seconds: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(int(16000 * seconds)) / 16000.0
    return (0.3 * np.sin(2 * np.pi * 180 * t) * (1 + np.sin(2 * np.pi * 3 * t)) + 0.02 * rng.standard_normal(t.size)
            ).astype(np.float32)


@pytest.fixture(scope="module")
def whisper_model(tmp_path_factory):
    """A small random ScanTalk with a (random) Whisper encoder, its weights included, and its mesh."""
    torch.manual_seed(0)
    cfg = ScanTalkConfig(latent=8, width=8, n_block=2, mlp_hidden=(8, 8), k_eig=16, temporal_layers=2,
                         audio=AudioEncoderConfig(kind="whisper", hf_config=WHISPER, freeze="all"))
    model = ScanTalk(cfg)
    with torch.no_grad():
        model.decoder.last_lin.weight.normal_(0, 1e-2)
        for net in (model.encoder, model.decoder):
            for blk in net.blocks:  # diffusion times that keep some modes and drop others
                blk.diffusion.diffusion_time.uniform_(1e-4, 3e-3)
    directory = save_checkpoint(model, tmp_path_factory.mktemp("lite") / "whisper")
    head = procedural_head(seed=1, resolution=600)
    ops = get_operators(head.vertices, head.faces, k_eig=16, method=cfg.operator_method, eps_mode=cfg.eps_mode)
    return model.eval(), directory, head, ops


def test_the_engine_equals_the_torch_model(whisper_model):
    model, directory, head, ops = whisper_model
    engine = lite.load_lite_model(directory)
    assert engine is not None and engine.engine == "numpy"
    wave = _speech(2.3)
    ref, _ = predict_displacements(model, head.vertices, head.faces, wave, 30.0, operators=ops, window_s=1.0,
                                   overlap_s=0.3)  # three cross-faded windows
    scale = float(np.abs(ref).max())
    assert scale > 1e-6  # the model moves the face: the comparison means something
    for workers in (1, 2):
        got, timings = lite.predict_displacements(engine, head.vertices, ops, wave, 30.0, window_s=1.0,
                                                  overlap_s=0.3, workers=workers)
        assert got.shape == ref.shape and got.dtype == np.float32 and timings["windows"] == 3.0
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-4 * scale)
    # a shorter encoder window: the torch model's inference_positions, the same function
    from scantalk.nn.inference import encoder_window

    kw = {"window_s": 0.5, "overlap_s": 0.15}  # 0.5 s windows fit in a 0.6 s encoder window
    with encoder_window(model, 0.6):
        short_ref, _ = predict_displacements(model, head.vertices, head.faces, wave, 30.0, operators=ops, **kw)
    short, _ = lite.predict_displacements(engine, head.vertices, ops, wave, 30.0, encoder_window_s=0.6, **kw)
    full, _ = lite.predict_displacements(engine, head.vertices, ops, wave, 30.0, **kw)
    np.testing.assert_allclose(short, short_ref, rtol=0, atol=1e-4 * scale)
    assert float(np.abs(short - full).max()) > 1e-3 * float(np.abs(full).max())  # a different window indeed
    assert engine.audio_encoder.inference_positions is None  # restored
    # latent cross-fades with past context: the same windows on both engines
    kw = {"window_s": 0.8, "overlap_s": 0.5, "context_s": 0.4, "blend": "latent"}
    lat_ref, t_ref = predict_displacements(model, head.vertices, head.faces, wave, 30.0, operators=ops, **kw)
    lat, t_lat = lite.predict_displacements(engine, head.vertices, ops, wave, 30.0, workers=2, **kw)
    np.testing.assert_allclose(lat, lat_ref, rtol=0, atol=1e-4 * scale)
    assert t_lat["windows"] == t_ref["windows"] > 3  # hops of 0.3 s
    assert float(np.abs(lat - ref).max()) > 1e-3 * scale  # other windows, another result


def test_stages_match_their_torch_counterparts(whisper_model):
    model, directory, _, _ = whisper_model
    engine = lite.load_lite_model(directory)
    wave = _speech(1.1, seed=2)
    x = torch.from_numpy(wave)[None]
    with torch.inference_mode():
        from scantalk.nn.audio.mel import log_mel_spectrogram

        mel_ref = log_mel_spectrogram(x).numpy()[0]
        feats_ref = model.audio_encoder.frame_features(x).numpy()[0].T  # (L, D)
        lat_ref = model.encode_audio(x, 33).numpy()[0]
        lstm_in = torch.randn(1, 17, 8)
        lstm_ref = model.lstm(lstm_in).numpy()[0]
        interp_ref = torch.nn.functional.interpolate(torch.from_numpy(feats_ref.T.copy())[None], size=33,
                                                     mode="linear", align_corners=True).numpy()[0].T
    np.testing.assert_allclose(log_mel(wave[None])[0], mel_ref, atol=2e-5)
    np.testing.assert_allclose(engine.audio_encoder.frame_features(wave), feats_ref, atol=2e-4)
    np.testing.assert_allclose(engine.audio_encoder.frame_features(wave, workers=2), feats_ref, atol=2e-4)
    np.testing.assert_allclose(engine.lstm(lstm_in.numpy()[0]), lstm_ref, atol=1e-5)
    np.testing.assert_allclose(interpolate_frames(feats_ref, 33), interp_ref, atol=1e-6)
    np.testing.assert_allclose(engine.encode_audio(wave, 33), lat_ref, atol=1e-4)
    assert isinstance(engine.audio_encoder, LiteWhisperEncoder) and isinstance(engine.lstm, LiteBiLSTM)


def test_a_wider_speech_path_runs_on_the_engine(tmp_path):
    import dataclasses

    torch.manual_seed(3)
    cfg = ScanTalkConfig(latent=8, width=8, n_block=1, mlp_hidden=(8,), k_eig=16, temporal_layers=2, temporal_width=20,
                         audio=AudioEncoderConfig(kind="whisper", hf_config=WHISPER, freeze="all"))
    model = ScanTalk(cfg).eval()
    directory = save_checkpoint(model, tmp_path / "wide")
    engine = lite.load_lite_model(directory)
    assert engine is not None and engine.projection is not None
    wave = _speech(0.9, seed=4)
    with torch.inference_mode():
        ref = model.encode_audio(torch.from_numpy(wave)[None], 27).numpy()[0]
    got = engine.encode_audio(wave, 27)
    assert got.shape == (27, 8)
    np.testing.assert_allclose(got, ref, atol=1e-4)
    # a checkpoint that lost its projection is refused, not run without it
    from safetensors.numpy import load_file, save_file

    weights = load_file(str(directory / "model.safetensors"))
    del weights["temporal_projection.weight"]
    save_file(weights, str(directory / "model.safetensors"))
    with pytest.raises(CheckpointError, match="temporal_projection"):
        lite.load_lite_model(directory)
    assert dataclasses.replace(cfg, temporal_width=0).speech_width == 8


def test_what_the_engine_does_not_run_is_left_to_torch(tiny_model_dir, whisper_model, tmp_path):
    assert lite.load_lite_model(tiny_model_dir) is None  # the log-mel encoder
    assert lite.load_lite_model(tmp_path) is None  # not a checkpoint
    _, directory, _, _ = whisper_model
    doc = json.loads((directory / "config.json").read_text())
    bad = tmp_path / "gru"
    bad.mkdir()
    (bad / "config.json").write_text(json.dumps({**doc, "model": {**doc["model"], "temporal": "gru"}}))
    assert lite.load_lite_model(bad) is None
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text(json.dumps(doc))
    (broken / "model.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(CheckpointError, match="cannot read the weights"):
        lite.load_lite_model(broken)


def test_pipeline_engines_agree_and_numpy_is_refused_where_it_cannot_run(whisper_model, tiny_model_dir):
    import scantalk

    _, directory, head, _ = whisper_model
    wave = (_speech(1.5, seed=4), 16000)
    a = scantalk.animate(head, wave, model=directory, engine="numpy")
    b = scantalk.animate(head, wave, model=directory, engine="torch")
    assert a.report["runtime"]["engine"] == "numpy" and b.report["runtime"]["engine"] == "torch"
    motion = float(np.abs(b.vertices - head.vertices[None]).max())
    np.testing.assert_allclose(a.vertices, b.vertices, rtol=0, atol=1e-4 * motion)
    assert scantalk.animate(head, wave, model=directory).report["runtime"]["engine"] == "numpy"  # auto
    with pytest.raises(ConfigError, match="numpy engine"):
        scantalk.animate(head, wave, model=tiny_model_dir, engine="numpy")
    with pytest.raises(ConfigError, match="engine must be one of"):
        scantalk.animate(head, wave, model=directory, engine="jax")


def test_the_default_model_runs_without_importing_torch(tmp_path):
    """The README's job on the embedded model (once the Whisper conversion is cached) in a fresh process
    that must never import torch; its output equals the torch engine's."""
    from scantalk.nn.audio.whisper_ct2 import load_whisper_encoder_weights

    load_whisper_encoder_weights()  # the one-time conversion (the cold path) fills the cache
    head = procedural_head(seed=2, resolution=900)
    mesh = tmp_path / "head.ply"
    from scantalk.geometry.io import write_mesh

    write_mesh(mesh, head)
    import soundfile as sf

    sf.write(tmp_path / "a.wav", _speech(1.2, seed=5), 16000)
    code = (
        "import sys\n"
        "from scantalk.cli import main\n"
        f"rc = main(['animate', {str(mesh)!r}, {str(tmp_path / 'a.wav')!r}, '-o', {str(tmp_path / 'np.npz')!r}, '-q'])\n"
        "assert rc == 0, rc\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=300)
    import scantalk
    from scantalk.export import read_npz

    ref = scantalk.animate(mesh, tmp_path / "a.wav", engine="torch")
    got = read_npz(tmp_path / "np.npz").vertices
    motion = float(np.abs(ref.vertices - head.vertices[None]).max())
    assert motion > 1e-5
    np.testing.assert_allclose(got, ref.vertices, rtol=0, atol=2e-4 * motion)
