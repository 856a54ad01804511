"""Checkpoints: our directory format, the published .pth.tar import, the CLI, and corrupt inputs."""

from __future__ import annotations

import json
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from scantalk.cli import main as cli_main
from scantalk.errors import CheckpointError
from scantalk.nn.audio import AudioEncoderConfig
from scantalk.nn.checkpoint import (
    CONFIG_NAME,
    WEIGHTS_NAME,
    import_reference_checkpoint,
    load_model,
    load_reference_state_dict,
    save_checkpoint,
)
from scantalk.nn.reference_keys import (
    infer_reference_config,
    ours_to_reference,
    reference_to_ours,
)
from scantalk.nn.scantalk import ScanTalk, ScanTalkConfig
from tests.support.audio import speechlike
from tests.support.models import (
    flame_ops_from_npz,
    randomize_last_layer,
    reference_num_frames,
)

#: a reference-shaped small HuBERT: standard kernels, head size 64 (so heads = hidden / 64 is right)
REF_HUBERT = {"hidden_size": 64, "num_hidden_layers": 1, "num_attention_heads": 1, "intermediate_size": 96,
              "conv_dim": [16] * 7, "num_conv_pos_embeddings": 8, "num_conv_pos_embedding_groups": 4}


def _ref_config(**changes) -> ScanTalkConfig:
    base = dict(latent=16, width=16, n_block=2, mlp_hidden=(16, 16), k_eig=128, temporal_layers=2,
                audio=AudioEncoderConfig(kind="hubert", hf_config=dict(REF_HUBERT)))
    base.update(changes)
    return ScanTalkConfig(**base)


@pytest.fixture(scope="module")
def model() -> ScanTalk:
    torch.manual_seed(5)
    m = ScanTalk(_ref_config())
    randomize_last_layer(m)
    with torch.no_grad():  # make the weight-norm gain non-trivial, so a wrong mapping would show
        g = m.audio_encoder.encoder.pos_conv_embed.conv.parametrizations.weight.original0
        g.mul_(torch.linspace(0.5, 1.5, g.shape[-1]))
    return m.eval()


def _outputs(m: ScanTalk, torch_sphere_k128) -> torch.Tensor:
    verts, ops = torch_sphere_k128
    return m.predict(verts, speechlike(9600, seed=3), ops, fps=30)


def test_save_load_round_trip_is_exact(model, torch_sphere_k128, tmp_path):
    out = save_checkpoint(model, tmp_path / "ckpt", extra={"epoch": 7})
    assert sorted(p.name for p in out.iterdir()) == ["README.md", CONFIG_NAME, WEIGHTS_NAME]  # no temp files left
    doc = json.loads((out / CONFIG_NAME).read_text())
    assert doc["format"] == "scantalk-checkpoint" and doc["version"] == 1 and doc["extra"] == {"epoch": 7}
    assert doc["model"]["audio"]["pretrained"] is None  # rebuildable offline
    assert doc["model"]["audio"]["hf_config"]["hidden_size"] == 64
    loaded = load_model(out)
    assert not loaded.training
    assert loaded.config.latent == model.config.latent
    for (k, a), (k2, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert k == k2 and torch.equal(a, b), k
    assert torch.equal(_outputs(model, torch_sphere_k128), _outputs(loaded, torch_sphere_k128))
    assert torch.equal(_outputs(load_model(out / CONFIG_NAME), torch_sphere_k128), _outputs(model, torch_sphere_k128))


def test_save_is_atomic_and_overwrites(model, tmp_path):
    from safetensors.torch import load_file

    d = save_checkpoint(model, tmp_path / "c", card="hello card")
    assert (d / "README.md").read_text() == "hello card"
    first = load_file(str(d / WEIGHTS_NAME))
    save_checkpoint(model, d)
    again = load_file(str(d / WEIGHTS_NAME))
    assert first.keys() == again.keys() and all(torch.equal(first[k], again[k]) for k in first)
    assert not list(d.glob(".*tmp"))
    assert (d / "README.md").read_text().startswith("# ScanTalk checkpoint")
    with pytest.raises(CheckpointError, match="not a directory"):
        (tmp_path / "file").write_text("x")
        save_checkpoint(model, tmp_path / "file")


def test_truncated_and_corrupt_files(model, tmp_path):
    d = save_checkpoint(model, tmp_path / "c")
    data = (d / WEIGHTS_NAME).read_bytes()
    (d / WEIGHTS_NAME).write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_model(d)
    (d / WEIGHTS_NAME).write_bytes(b"")
    with pytest.raises(CheckpointError, match=WEIGHTS_NAME):
        load_model(d)
    (d / WEIGHTS_NAME).unlink()
    with pytest.raises(CheckpointError, match="missing"):
        load_model(d)
    (d / CONFIG_NAME).write_text("{broken")
    with pytest.raises(CheckpointError, match=CONFIG_NAME):
        load_model(d)
    (d / CONFIG_NAME).write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(CheckpointError, match="not a scantalk checkpoint"):
        load_model(d)
    with pytest.raises(CheckpointError, match="not found"):
        load_model(tmp_path / "nowhere")
    d2 = save_checkpoint(model, tmp_path / "c2")
    assert isinstance(load_model(d2 / WEIGHTS_NAME), ScanTalk)  # the weights file names its directory
    bare = tmp_path / "bare.safetensors"
    bare.write_bytes((d2 / WEIGHTS_NAME).read_bytes())
    with pytest.raises(CheckpointError, match="no config"):
        load_model(bare)


def test_config_weight_mismatch_and_missing_keys(model, tmp_path):
    from safetensors.torch import load_file, save_file

    d = save_checkpoint(model, tmp_path / "c")
    doc = json.loads((d / CONFIG_NAME).read_text())
    doc["model"]["width"] = 24
    (d / CONFIG_NAME).write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="size mismatches"):
        load_model(d)
    d = save_checkpoint(model, tmp_path / "c3")
    sd = load_file(str(d / WEIGHTS_NAME))
    del sd["decoder.block_1.diffusion.diffusion_time"]
    sd["extra.weight"] = torch.zeros(2)
    save_file(sd, str(d / WEIGHTS_NAME))
    with pytest.raises(CheckpointError, match=r"missing keys \(1\): decoder.block_1.diffusion.diffusion_time"):
        load_model(d)
    doc = json.loads((d / CONFIG_NAME).read_text())
    doc["model"]["temporal"] = "bogus"
    (d / CONFIG_NAME).write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="invalid model config"):
        load_model(d)


def _fake_reference(state: dict[str, torch.Tensor], path: Path) -> Path:
    """A file shaped like the authors' release: torch.save of {'epoch', 'autoencoder_state_dict', 'optimizer_state_dict'}."""
    torch.save({"epoch": 199, "autoencoder_state_dict": state,
                "optimizer_state_dict": {"state": {}, "param_groups": [{"lr": 1e-4, "params": [0, 1]}]}}, path)
    return path


def test_reference_import_round_trip_random_model(model, torch_sphere_k128, tmp_path):
    ref_sd = ours_to_reference(model.state_dict())
    assert "audio_encoder.encoder.pos_conv_embed.conv.weight_g" in ref_sd
    assert not any("parametrizations" in k for k in ref_sd)
    src = _fake_reference(ref_sd, tmp_path / "scantalk_mse.pth.tar")
    direct = load_model(src)
    assert torch.equal(_outputs(direct, torch_sphere_k128), _outputs(model, torch_sphere_k128))
    out = import_reference_checkpoint(src, tmp_path / "imported")
    doc = json.loads((out / CONFIG_NAME).read_text())
    assert doc["extra"]["imported_from"] == "scantalk_mse.pth.tar" and len(doc["extra"]["sha256"]) == 64
    assert "CC BY-NC" in (out / "README.md").read_text()
    reloaded = load_model(out)
    assert torch.equal(_outputs(reloaded, torch_sphere_k128), _outputs(model, torch_sphere_k128))
    with pytest.raises(CheckpointError, match="already holds"):
        import_reference_checkpoint(src, out)
    import_reference_checkpoint(src, out, overwrite=True)


def test_inferred_config_matches_the_architecture(model):
    cfg = infer_reference_config(ours_to_reference(model.state_dict()))
    assert (cfg.latent, cfg.width, cfg.n_block, cfg.mlp_hidden, cfg.temporal, cfg.temporal_layers) == (
        16, 16, 2, (16, 16), "lstm", 2)
    hf = cfg.audio.hf_config
    for k, v in REF_HUBERT.items():
        assert hf[k] == v, k
    assert infer_reference_config(model.state_dict(), num_attention_heads=4).audio.hf_config["num_attention_heads"] == 4


def test_reference_loader_refuses_unsafe_or_foreign_files(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("executed!",))

    bad = tmp_path / "evil.pth.tar"
    with open(bad, "wb") as fh:
        pickle.dump({"autoencoder_state_dict": Evil()}, fh)
    with pytest.raises(CheckpointError, match="weights_only"):
        load_reference_state_dict(bad)
    other = tmp_path / "other.pth"
    torch.save({"model": {"fc.weight": torch.zeros(2, 2)}}, other)
    with pytest.raises(CheckpointError, match="no ScanTalk state dict"):
        load_model(other)
    trunc = tmp_path / "trunc.pth.tar"
    torch.save({"autoencoder_state_dict": {"encoder.first_lin.weight": torch.zeros(32, 3)}}, trunc)
    raw = trunc.read_bytes()
    trunc.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError):
        load_model(trunc)
    assert zipfile.is_zipfile(other)  # torch.save's format: a zip, read without executing code


def test_cli_import_checkpoint(model, tmp_path, capsys):
    src = _fake_reference(ours_to_reference(model.state_dict()), tmp_path / "ref.pth.tar")
    out = tmp_path / "cli_out"
    assert cli_main(["import-checkpoint", str(src), str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["audio_hidden_size"] == 64 and Path(summary["output"]) == out
    assert (out / WEIGHTS_NAME).is_file()
    assert cli_main(["import-checkpoint", str(src), str(out)]) == 1  # exists, no --force
    assert "already holds" in capsys.readouterr().err
    assert cli_main(["import-checkpoint", str(src), str(out), "--force"]) == 0


def test_public_load_model_entry_point(model, tmp_path):
    import scantalk

    d = save_checkpoint(model, tmp_path / "c")
    assert isinstance(scantalk.load_model(d), ScanTalk)


@pytest.mark.shared
def test_scantalk_small_import_parity(shared_file, tmp_path):
    """The golden small model written as a published .pth.tar -> import -> reload -> the golden outputs."""
    from safetensors.torch import load_file

    ref_sd = load_file(str(shared_file("parity/scantalk_small.safetensors")))
    src = _fake_reference(ref_sd, tmp_path / "small.pth.tar")
    out = import_reference_checkpoint(src, tmp_path / "small", num_attention_heads=4)
    m = load_model(out)
    conf = json.loads(shared_file("parity/scantalk_small_config.json").read_text())
    for k, v in conf["hubert_config_overrides"].items():
        assert m.config.audio.hf_config[k] == v, k
    assert {k: v.shape for k, v in reference_to_ours(ref_sd).items()} == {k: v.shape for k, v in m.state_dict().items()}
    g = np.load(shared_file("parity/scantalk_small.npz"))
    ops = flame_ops_from_npz(shared_file("parity/operators_FLAME_sample.npz"))
    tmpl = torch.from_numpy(g["template"])
    # the stored audio_input is already normalised; the encoder's own normalisation leaves it unchanged (to 1e-7)
    wav = torch.from_numpy(g["audio_input"])
    frames = reference_num_frames(wav.shape[0], 30)  # the published predict's frame rule made the goldens
    with torch.no_grad():
        pred = m.eval()(tmpl, wav, ops, frames)
    disp = (pred - tmpl).numpy()
    ref = g["predict_decoder_out_disp"]
    assert np.abs(disp - ref).max() / np.abs(ref).max() < 1e-5
    # the raw excerpt through the encoder's normalisation gives the same motion
    with torch.no_grad():
        pred_raw = m(tmpl, torch.from_numpy(g["audio_raw"]), ops, frames)
    assert np.abs((pred_raw - tmpl).numpy() - ref).max() / np.abs(ref).max() < 1e-4
