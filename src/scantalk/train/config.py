"""The training configuration: frozen dataclasses read from TOML or JSON files.

A config file has one table per section below; every key is optional except at least one
``[[data.datasets]]`` entry. Unknown keys are errors (a typo must not be silently ignored).
Example (TOML)::

    [model]                       # keyword arguments of scantalk.nn.scantalk.ScanTalkConfig
    latent_channels = 32

    [[data.datasets]]
    kind = "vocaset"              # vocaset | vocaset-official | biwi6 | multiface | generic | auto
    root = "/data/vocaset"
    lip_mask = "/data/masks/FLAME_lips_idx.mat"
    upper_mask = "/data/masks/upper_mask.npy"

    [optim]
    lr = 1e-4

    [train]
    epochs = 200

Relative paths in the file are resolved against the file's folder. Values can be overridden
from the command line with dotted keys (``train.epochs=3``), see :func:`apply_overrides`.
The resolved config is written next to the checkpoints as ``train_config.json``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from scantalk.errors import ConfigError
from scantalk.train.losses import LossWeights

__all__ = [
    "DatasetSpec",
    "DataConfig",
    "OperatorConfig",
    "OptimConfig",
    "LoopConfig",
    "TrainConfig",
    "load_config",
    "config_from_dict",
    "config_to_dict",
    "apply_overrides",
]

DATASET_KINDS = ("auto", "vocaset", "vocaset-official", "biwi6", "multiface", "generic")
BEST_METRICS = ("val_loss", "lve", "mve")


@dataclass(frozen=True)
class DatasetSpec:
    """One dataset of the training pool.

    Attributes:
        kind: the on-disk layout (``scantalk.data.datasets.DATASET_FORMATS``): ``vocaset``
            (FaceFormer layout: ``vertices_npy/`` + ``wav/`` + ``templates.pkl``),
            ``vocaset-official`` (``data_verts.npy`` release), ``biwi6``, ``multiface``,
            ``generic`` (the documented scantalk layout, docs/interfaces.md) or ``auto``
            (detected from the files).
        root: the dataset's folder.
        name: a label for logs, metrics and ``Sequence.dataset`` (default: the adapter's
            own name, e.g. ``vocaset``); must be unique in the pool.
        split: split protocol: empty = the default (``scantalk``, by subject, the paper's;
            ``dataset`` for the generic layout), ``scantalk``, ``faceformer`` /
            ``codetalker`` (subjects and sentence ranges), ``dataset`` (the ``splits`` of a
            generic ``dataset.json``), a split JSON file, or ``all`` (every sequence in
            train, no val/test).
        check: ``quick`` (headers only at start-up) or ``full`` (read every frame and audio
            clip at start-up, so that no bad sequence is met mid-epoch).
        lip_mask: file of 0-based (``.npy``/``.txt``) or 1-based (``.mat``) lip vertex ids of
            this dataset's topology, for the lip-masked loss and LVE; empty = derived
            automatically from the neutral mesh when possible, else lip metrics are skipped.
        upper_mask: file of upper-face vertex ids (for FDD); same rules as ``lip_mask``.
        options: extra keyword arguments of the dataset adapter (``faces_mesh`` for VOCAset,
            ``fps``, ``include_emotional`` for BIWI_6 ...).
    """

    kind: str
    root: str
    name: str = ""
    split: str = ""
    check: str = "quick"
    lip_mask: str = ""
    upper_mask: str = ""
    options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in DATASET_KINDS:
            raise ConfigError(f"data.datasets.kind must be one of {DATASET_KINDS}, got {self.kind!r}")
        if self.check not in ("quick", "full"):
            raise ConfigError(f"data.datasets.check must be quick or full, got {self.check!r}")
        if not self.root:
            raise ConfigError("data.datasets.root is empty: give the dataset's folder")

    @property
    def label(self) -> str:
        """The dataset's label in logs: ``name``, else ``kind`` (``vocaset-official`` -> ``vocaset``)."""
        if self.name:
            return self.name
        return "vocaset" if self.kind.startswith("vocaset") else self.kind


@dataclass(frozen=True)
class DataConfig:
    """Where the sequences come from and how they are loaded.

    Attributes:
        datasets: the datasets of the pool (one model on all of them: the multi-dataset setting).
        num_workers: DataLoader worker processes that read sequences (0 = in the main process).
        max_sequences: keep at most this many sequences per split and dataset (0 = all); for
            smoke tests.
        shuffle: shuffle the training sequences every epoch (seeded by ``train.seed`` and the epoch).
    """

    datasets: tuple[DatasetSpec, ...] = ()
    num_workers: int = 0
    max_sequences: int = 0
    shuffle: bool = True

    def __post_init__(self) -> None:
        if self.num_workers < 0:
            raise ConfigError(f"data.num_workers must be >= 0, got {self.num_workers}")
        if self.max_sequences < 0:
            raise ConfigError(f"data.max_sequences must be >= 0, got {self.max_sequences}")
        names = [d.label for d in self.datasets]
        if len(set(names)) != len(names):
            raise ConfigError(f"data.datasets names must be unique (set name = ...), got {names}")


@dataclass(frozen=True)
class OperatorConfig:
    """Surface operators, computed once per neutral mesh through the on-disk operator cache.

    ``k_eig``, the Laplacian method and the epsilon mode are part of the MODEL (``[model]``
    keys ``k_eig``, ``operator_method``, ``eps_mode``), so that a checkpoint always gets the
    operators it was trained with; only where they are cached is a training setting.

    Attributes:
        cache_dir: operator cache folder (empty = ``SCANTALK_CACHE_DIR`` or the user cache).
    """

    cache_dir: str = ""


@dataclass(frozen=True)
class OptimConfig:
    """The optimiser (Adam, as the paper).

    Attributes:
        lr: learning rate (1e-4 in the paper).
        betas: Adam's (beta1, beta2).
        weight_decay: L2 weight decay (0 in the paper).
        grad_clip: max global gradient norm, applied AFTER backward with clip_grad_norm_
            (0 = no clipping).
        accumulate: sequences whose gradients are summed (averaged) per optimiser step
            (1 = one sequence per step, the paper).
        frame_chunk: decode the frames in chunks of this many under activation
            checkpointing, to bound training memory on long sequences or big meshes
            (0 = all frames at once). Exact: the loss and gradients do not change.
        lr_steps: a piecewise-constant schedule, ``[[step, lr], ...]`` with increasing steps:
            from optimiser step ``step`` on the learning rate is ``lr`` (before the first
            entry it is ``lr``). Applied at every step, so a resumed run follows the config.
        lr_scale: learning-rate multipliers by the model's top-level module (``encoder``,
            ``decoder``, ``audio_embedding``, ``lstm``, ...), e.g. ``{ decoder = 5.0 }``: those
            parameters train at ``lr x scale`` throughout the schedule, the others at ``lr``.
    """

    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    accumulate: int = 1
    frame_chunk: int = 0
    lr_steps: tuple[tuple[int, float], ...] = ()
    lr_scale: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ConfigError(f"optim.lr must be > 0, got {self.lr}")
        steps = [int(s) for s, _ in self.lr_steps]
        if any(s < 0 for s in steps) or steps != sorted(set(steps)):
            raise ConfigError(f"optim.lr_steps must have increasing steps >= 0, got {list(self.lr_steps)}")
        if not all(lr > 0 and math.isfinite(lr) for _, lr in self.lr_steps):
            raise ConfigError(f"optim.lr_steps learning rates must be > 0, got {list(self.lr_steps)}")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 and math.isfinite(v)
                   for v in self.lr_scale.values()):
            raise ConfigError(f"optim.lr_scale multipliers must be numbers > 0, got {self.lr_scale}")
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ConfigError(f"optim.betas must be two numbers in [0, 1), got {self.betas}")
        if self.weight_decay < 0:
            raise ConfigError(f"optim.weight_decay must be >= 0, got {self.weight_decay}")
        if self.grad_clip < 0:
            raise ConfigError(f"optim.grad_clip must be >= 0, got {self.grad_clip}")
        if self.accumulate < 1:
            raise ConfigError(f"optim.accumulate must be >= 1, got {self.accumulate}")
        if self.frame_chunk < 0:
            raise ConfigError(f"optim.frame_chunk must be >= 0, got {self.frame_chunk}")

    def lr_at(self, step: int) -> float:
        """The learning rate of optimiser step ``step`` (0-based count of steps already taken)."""
        lr = self.lr
        for start, value in self.lr_steps:
            if step >= start:
                lr = float(value)
        return lr


@dataclass(frozen=True)
class LoopConfig:
    """The training loop, checkpoints and logs.

    Attributes:
        epochs: passes over the training sequences (200 in the paper).
        seed: seed of every random generator (python, numpy, torch); rank r of a DDP run
            uses ``seed + r`` for dropout and augmentation, the same ``seed`` for the weights.
        device: ``auto`` (CUDA when available, else CPU), ``cpu``, ``cuda`` or ``cuda:N``.
        val_every: validate (loss + LVE/MVE/FDD) every N epochs (0 = never).
        save_every_steps: also write the ``last`` checkpoint every N optimiser steps
            (0 = only at the end of each epoch).
        best_metric: the validation number that selects the ``best`` checkpoint (lower is
            better): ``val_loss``, ``lve`` or ``mve``; falls back to ``val_loss`` when the
            masks needed for LVE are unknown.
        frozen_encoder: freeze the audio encoder and precompute its features once per
            sequence (cached on disk); only the rest of the model is trained.
        feature_cache: folder of the frozen-encoder feature cache (empty = ``OUT/features``).
        max_steps: stop after this many optimiser steps in total (0 = no limit); the run can
            be continued with ``--resume``.
        deterministic: ``torch.use_deterministic_algorithms(True)``.
        progress: show tqdm progress bars (rank 0 only).
        tensorboard: also write TensorBoard logs when ``torch.utils.tensorboard`` imports.
        find_unused_parameters: DDP option, needed when some parameters may get no gradient
            in a step (HuBERT's SpecAugment embedding).
        keep_last_val_predictions: save the validation predictions of the last validation
            as ``OUT/predictions/val_<name>.npy``.
        decode_frames: decode (and score) only a random contiguous window of this many
            frames per training step (0 = every frame). The audio encoder and the temporal
            module still see the whole sequence, so the latents keep their full context;
            only the per-frame decoder, most of the cost, runs on fewer frames. Validation
            always decodes every frame.
    """

    epochs: int = 200
    seed: int = 0
    device: str = "auto"
    val_every: int = 1
    save_every_steps: int = 0
    best_metric: str = "val_loss"
    frozen_encoder: bool = False
    feature_cache: str = ""
    max_steps: int = 0
    deterministic: bool = False
    progress: bool = True
    tensorboard: bool = True
    find_unused_parameters: bool = True
    keep_last_val_predictions: bool = False
    decode_frames: int = 0

    def __post_init__(self) -> None:
        if self.decode_frames < 0 or self.decode_frames == 1:
            raise ConfigError(f"train.decode_frames must be 0 (all) or >= 2, got {self.decode_frames}")
        if self.epochs < 0:
            raise ConfigError(f"train.epochs must be >= 0, got {self.epochs}")
        if self.val_every < 0 or self.save_every_steps < 0 or self.max_steps < 0:
            raise ConfigError("train.val_every, train.save_every_steps and train.max_steps must be >= 0")
        if self.best_metric not in BEST_METRICS:
            raise ConfigError(f"train.best_metric must be one of {BEST_METRICS}, got {self.best_metric!r}")
        if not (self.device in ("auto", "cpu", "cuda") or self.device.startswith("cuda:")):
            raise ConfigError(f"train.device must be auto, cpu, cuda or cuda:N, got {self.device!r}")


@dataclass(frozen=True)
class TrainConfig:
    """The whole training configuration.

    Attributes:
        model: keyword arguments of ``scantalk.nn.scantalk.ScanTalkConfig`` (the architecture,
            including the audio encoder); empty = the paper's defaults.
        init_from: a checkpoint (our directory or a published ``.pth.tar``) whose weights start
            the training; its config replaces ``model``. Empty = random initialisation.
        data, operators, optim, loss, train: the sections documented in their classes.
    """

    model: dict[str, Any] = field(default_factory=dict)
    init_from: str = ""
    data: DataConfig = field(default_factory=DataConfig)
    operators: OperatorConfig = field(default_factory=OperatorConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossWeights = field(default_factory=LossWeights)
    train: LoopConfig = field(default_factory=LoopConfig)

    def __post_init__(self) -> None:
        if not self.data.datasets:
            raise ConfigError("the config names no dataset: add at least one [[data.datasets]] entry")


# ----------------------------------------------------------------------------------------------
# (de)serialisation


def _convert(value: Any, tp: Any, where: str) -> Any:
    """Check and convert a parsed TOML/JSON value to the annotated field type."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        return _build(tp, value, where)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin in (dict, Mapping):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table, got {type(value).__name__}")
        return dict(value)
    if origin in (typing.Union, types.UnionType):
        raise ConfigError(f"{where}: union types are not supported in the config")  # pragma: no cover
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value  # pragma: no cover - Any


def _build(cls: type, data: Mapping[str, Any], where: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; valid keys: {sorted(names)}")
    kwargs = {k: _convert(v, hints[k], f"{where}.{k}" if where else k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except TypeError as exc:  # pragma: no cover - missing required key
        raise ConfigError(f"{where or 'config'}: {exc}") from exc
    except ConfigError as exc:
        raise ConfigError(f"{where or 'config'}: {exc}") from exc


def config_from_dict(data: Mapping[str, Any], *, base_dir: Path | None = None, source: str = "config") -> TrainConfig:
    """Build a :class:`TrainConfig` from a parsed mapping.

    Args:
        data: the parsed TOML/JSON document.
        base_dir: folder that relative dataset roots, mask files and ``init_from`` are
            resolved against (the config file's folder); None = leave them as they are.
        source: the file name used in error messages.

    Raises:
        ConfigError: an unknown key, a wrong type or an invalid value (naming ``source``).
    """
    data = dict(data)
    if base_dir is not None:
        data = _resolve_paths(data, base_dir)
    try:
        return _build(TrainConfig, data, "")
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from exc


def _resolve_paths(data: dict[str, Any], base_dir: Path) -> dict[str, Any]:
    def fix(p: Any) -> Any:
        if isinstance(p, str) and p and not Path(p).expanduser().is_absolute():
            return str((base_dir / p).resolve())
        if isinstance(p, str) and p:
            return str(Path(p).expanduser())
        return p

    out = dict(data)
    if "init_from" in out:
        out["init_from"] = fix(out["init_from"])
    section = out.get("data")
    if isinstance(section, Mapping) and isinstance(section.get("datasets"), list):
        section = dict(section)
        fixed = []
        for ds in section["datasets"]:
            if isinstance(ds, Mapping):
                ds = dict(ds)
                for key in ("root", "lip_mask", "upper_mask"):
                    if key in ds:
                        ds[key] = fix(ds[key])
                if isinstance(ds.get("split"), str) and ds["split"].endswith(".json"):
                    ds["split"] = fix(ds["split"])
                opts = ds.get("options")
                if isinstance(opts, Mapping) and isinstance(opts.get("faces_mesh"), str):
                    ds["options"] = {**opts, "faces_mesh": fix(opts["faces_mesh"])}
            fixed.append(ds)
        section["datasets"] = fixed
        out["data"] = section
    for sec, key in (("operators", "cache_dir"), ("train", "feature_cache")):
        s = out.get(sec)
        if isinstance(s, Mapping) and key in s:
            s = dict(s)
            s[key] = fix(s[key])
            out[sec] = s
    return out


def read_config_file(path: str | Path) -> dict[str, Any]:
    """Parse a ``.toml`` or ``.json`` config file into a plain mapping (paths not resolved)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        if path.suffix.lower() == ".toml":
            with path.open("rb") as fh:
                return tomllib.load(fh)
        if path.suffix.lower() == ".json":
            with path.open("r", encoding="utf-8") as fh:
                data = json.load(fh)
            if not isinstance(data, dict):
                raise ConfigError(f"{path}: the top level must be an object")
            return data
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot parse: {exc}") from exc
    raise ConfigError(f"{path}: config files must end in .toml or .json")


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> TrainConfig:
    """Read a TOML or JSON config file, apply ``key=value`` overrides and validate it.

    Relative paths inside the file are resolved against the file's folder.

    Raises:
        ConfigError: missing/unparsable file, unknown key, wrong type or invalid value.
    """
    path = Path(path)
    data = read_config_file(path)
    data = apply_overrides(data, overrides)
    return config_from_dict(data, base_dir=path.resolve().parent, source=str(path))


def apply_overrides(data: Mapping[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """Return a copy of ``data`` with dotted ``section.key=value`` overrides applied.

    The value is parsed as TOML (``3``, ``1e-4``, ``true``, ``"text"``, ``[0.9, 0.99]``);
    anything that does not parse is taken as a plain string.

    Raises:
        ConfigError: an override without ``=`` or an empty key.
    """
    out: dict[str, Any] = json.loads(json.dumps(data))  # deep copy of plain data
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like section.key=value")
        key, raw = item.split("=", 1)
        parts = [p for p in key.strip().split(".") if p]
        if not parts:
            raise ConfigError(f"override {item!r} has an empty key")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        node = out
        for p in parts[:-1]:
            child = node.get(p)
            if not isinstance(child, dict):
                child = {}
                node[p] = child
            node = child
        node[parts[-1]] = value
    return out


def config_to_dict(cfg: TrainConfig) -> dict[str, Any]:
    """The config as plain JSON-serialisable data (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))
