"""TrainConfig: TOML / JSON files, validation, overrides, path resolution."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from scantalk.errors import ConfigError
from scantalk.train.config import (
    TrainConfig,
    apply_overrides,
    config_to_dict,
    load_config,
)

REPO = Path(__file__).resolve().parents[2]

TOML = """
[model]
latent_channels = 16

[[data.datasets]]
kind = "generic"
root = "data/syn"
lip_mask = "masks/lips.npy"

[optim]
lr = 3e-4
betas = [0.8, 0.99]

[loss]
velocity = 0.5

[train]
epochs = 7
"""


def test_toml_is_read_and_relative_paths_resolve_against_the_file(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text(TOML)
    cfg = load_config(f)
    assert isinstance(cfg, TrainConfig)
    assert cfg.model == {"latent_channels": 16}
    assert cfg.optim.lr == 3e-4 and cfg.optim.betas == (0.8, 0.99)
    assert cfg.loss.velocity == 0.5 and cfg.loss.mse == 1.0
    assert cfg.train.epochs == 7 and cfg.train.seed == 0
    ds = cfg.data.datasets[0]
    assert Path(ds.root) == (tmp_path / "data/syn").resolve()
    assert Path(ds.lip_mask) == (tmp_path / "masks/lips.npy").resolve()
    assert ds.label == "generic"


def test_json_round_trip(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text(TOML)
    cfg = load_config(f)
    j = tmp_path / "c.json"
    j.write_text(json.dumps(config_to_dict(cfg)))
    assert load_config(j) == cfg


def test_overrides_parse_values_as_toml(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text(TOML)
    cfg = load_config(f, ["train.epochs=3", "optim.lr=1e-3", "train.device=cpu", "train.frozen_encoder=true"])
    assert cfg.train.epochs == 3 and cfg.optim.lr == 1e-3 and cfg.train.device == "cpu" and cfg.train.frozen_encoder
    assert apply_overrides({}, ["a.b.c=[1, 2]"]) == {"a": {"b": {"c": [1, 2]}}}
    with pytest.raises(ConfigError):
        apply_overrides({}, ["noequals"])


@pytest.mark.parametrize(
    "extra, match",
    [
        ("[train]\nepochz = 3\n", "unknown key"),
        ("[optim]\nlr = -1.0\n", "optim.lr"),
        ("[optim]\nlr = 'fast'\n", "expected a number"),
        ("[train]\nbest_metric = 'fdd'\n", "best_metric"),
        ("[loss]\nlip = -2\n", "lip"),
    ],
)
def test_bad_values_name_the_file_and_key(tmp_path: Path, extra: str, match: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text('[[data.datasets]]\nkind = "generic"\nroot = "x"\n' + extra)
    with pytest.raises(ConfigError, match=match) as info:
        load_config(f)
    assert "bad.toml" in str(info.value)


def test_missing_datasets_and_bad_kind(tmp_path: Path) -> None:
    f = tmp_path / "empty.toml"
    f.write_text("[train]\nepochs = 1\n")
    with pytest.raises(ConfigError, match="no dataset"):
        load_config(f)
    f.write_text('[[data.datasets]]\nkind = "voca"\nroot = "x"\n')
    with pytest.raises(ConfigError, match="kind"):
        load_config(f)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.toml")
    (tmp_path / "broken.toml").write_text("[train\n")
    with pytest.raises(ConfigError, match="cannot parse"):
        load_config(tmp_path / "broken.toml")


def test_duplicate_dataset_labels_are_rejected(tmp_path: Path) -> None:
    f = tmp_path / "dup.toml"
    f.write_text('[[data.datasets]]\nkind = "generic"\nroot = "a"\n[[data.datasets]]\nkind = "generic"\nroot = "b"\n')
    with pytest.raises(ConfigError, match="unique"):
        load_config(f)


@pytest.mark.parametrize("name", sorted(p.name for p in (REPO / "configs").glob("*.toml")))
def test_shipped_example_configs_are_valid(name: str) -> None:
    from scantalk.nn.scantalk import ScanTalkConfig

    cfg = load_config(REPO / "configs" / name)
    assert cfg.data.datasets and cfg.optim.lr > 0
    model = ScanTalkConfig.from_dict(cfg.model)  # the [model] table is a valid architecture
    assert model.k_eig == 128 and model.latent == 32
