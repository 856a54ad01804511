"""The ScanTalk trainer: one code path for a single process and for ``torchrun`` DDP.

What one run does (``scantalk train CONFIG``, or :func:`train` from Python):

1. Reads the datasets of the config into train / val splits (one :class:`Sequence` per step,
   as the paper); a DataLoader with ``data.num_workers`` worker processes reads them
   (``collate = identity``). Each DDP rank gets a disjoint shard of every epoch.
2. Computes the surface operators ONCE per neutral mesh through the on-disk operator cache
   (key: the neutral's vertices and faces) and keeps them in memory for the whole run.
3. Trains with Adam (lr 1e-4 by default), the losses of :mod:`scantalk.train.losses`,
   gradient clipping AFTER ``backward`` (``clip_grad_norm_``), optional gradient
   accumulation and frame chunking (activation checkpointing of the decoder).
4. Validates every ``train.val_every`` epochs: loss, and LVE / MVE / FDD through
   ``scantalk.evaluate.metrics.compute_metrics`` when the lip / upper-face masks are known.
5. Writes, on rank 0 only, atomically (temp folder + rename):

   * ``OUT/checkpoints/last/``: ``config.json`` + ``model.safetensors`` (our model format,
     loadable with ``scantalk.nn.checkpoint.load_model``) + ``trainer_state.safetensors``
     (optimiser tensors, torch RNG states) + ``trainer_state.json`` (epoch, position in the
     epoch, step, best metric, numpy/python RNG states, history) -- every epoch and every
     ``train.save_every_steps`` optimiser steps;
   * ``OUT/checkpoints/best/``: the model with the best validation metric;
   * ``OUT/log.csv`` (long format: one row per logged number), ``OUT/train_config.json``,
     ``OUT/summary.json`` and TensorBoard event files when TensorBoard is installed.

``--resume`` continues from ``OUT/checkpoints/last`` after a crash or a kill: the model,
optimiser, RNG states and the position inside the epoch are restored, so nothing is lost
beyond the last save, and a resumed run reproduces the uninterrupted one.

Frozen-encoder mode (``train.frozen_encoder``): the audio encoder is frozen and its features
are computed once per sequence and cached (:mod:`scantalk.train.features`); only the audio
projection, the temporal module and the mesh encoder / decoder are trained. The saved model
is still the full model (the frozen encoder's weights included) and runs from raw audio.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import logging
import math
import os
import random
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from scantalk.atomic import atomic_write_text
from scantalk.errors import CheckpointError, ConfigError, DataError, ScanTalkError
from scantalk.train.config import DatasetSpec, TrainConfig, config_to_dict
from scantalk.train.distributed import (
    DistInfo,
    all_reduce_mean,
    barrier,
    init_distributed,
    shard_indices,
    shutdown_distributed,
    wrap_model,
)
from scantalk.train.losses import scantalk_loss

__all__ = ["Trainer", "TrainResult", "SplitData", "train", "select_device", "seed_everything", "StepModule", "state_dict_sha256"]

log = logging.getLogger(__name__)

TRAINER_STATE_VERSION = 1


# ----------------------------------------------------------------------------------------------
# small utilities


def select_device(name: str, info: DistInfo | None = None) -> torch.device:
    """``auto`` -> ``cuda:LOCAL_RANK`` when CUDA is available, else ``cpu``."""
    local = 0 if info is None else info.local_rank
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError("train.device = 'cuda' but no CUDA device is available")
        return torch.device("cuda", local % max(torch.cuda.device_count(), 1))
    return torch.device(name)


def seed_everything(seed: int) -> None:
    """Seed python's ``random``, numpy's global generator and torch (CPU and CUDA)."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


def _step_seed(seed: int, rank: int, micro_step: int) -> int:
    """A seed for one micro-step, independent of history (makes resume reproducible)."""
    h = hashlib.sha256(f"{seed}/{rank}/{micro_step}".encode()).digest()
    return int.from_bytes(h[:7], "little")


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, text, fsync=True)


def _swap_in_directory(tmp: Path, target: Path) -> None:
    """Replace ``target`` by the complete folder ``tmp`` (crash-safe).

    ``target`` is renamed to ``target.old`` first; readers fall back to ``.old`` when
    ``target`` is missing (a crash between the two renames), see :func:`_existing_checkpoint`.
    """
    old = target.with_name(target.name + ".old")
    if old.exists():
        shutil.rmtree(old)
    if target.exists():
        os.replace(target, old)
    os.replace(tmp, target)
    if old.exists():
        shutil.rmtree(old, ignore_errors=True)


def _existing_checkpoint(target: Path) -> Path | None:
    """``target`` if it is complete, else ``target.old`` if that is complete, else None."""
    for cand in (target, target.with_name(target.name + ".old")):
        if (cand / "trainer_state.json").is_file() and (cand / "model.safetensors").is_file():
            return cand
    return None


def _array_sha(*arrays: np.ndarray) -> str:
    h = hashlib.sha1()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------
# data


@dataclass
class SplitData:
    """The sequences of one split: ``items[i]`` loads sequence i (a ``Sequence`` record)."""

    items: Sequence[Any]
    datasets: list[str] = field(default_factory=list)  # dataset label of each item


def _seq_field(seq: Any, name: str) -> Any:
    if isinstance(seq, dict):
        return seq[name]
    return getattr(seq, name)


def _sequence_to_sample(seq: Any, label: str) -> dict[str, Any]:
    """A ``Sequence`` record -> the plain dict a training step consumes (checked)."""
    name = str(_seq_field(seq, "name"))
    audio = np.array(_seq_field(seq, "audio"), dtype=np.float32).reshape(-1)  # copies: writable, not mmap
    template = np.array(_seq_field(seq, "template"), dtype=np.float32)
    vertices = np.array(_seq_field(seq, "vertices"), dtype=np.float32)
    faces = _seq_field(seq, "faces")
    faces = None if faces is None else np.asarray(faces, dtype=np.int64)
    if template.ndim != 2 or template.shape[1] != 3:
        raise DataError(f"{label}/{name}: template must be (V, 3), got {template.shape}")
    if vertices.ndim != 3 or vertices.shape[1:] != template.shape:
        raise DataError(f"{label}/{name}: vertices {vertices.shape} do not match the template {template.shape}")
    if vertices.shape[0] < 1:
        raise DataError(f"{label}/{name}: the sequence has no frames")
    if not (np.isfinite(vertices).all() and np.isfinite(template).all()):
        raise DataError(f"{label}/{name}: NaN or infinite vertex positions")
    if audio.size == 0 or not np.isfinite(audio).all():
        raise DataError(f"{label}/{name}: empty audio or NaN/inf samples")
    return {
        "name": name,
        "dataset": label,
        "subject": str(_seq_field(seq, "subject")),
        "topology": str(_seq_field(seq, "topology")),
        "fps": float(_seq_field(seq, "fps")),
        "audio": audio,
        "template": template,
        "faces": faces,
        "vertices": vertices,
    }


class _SequenceDataset(torch.utils.data.Dataset):
    """Reads sequences in DataLoader workers; a bad sequence becomes a skip record, not a crash."""

    def __init__(self, split: SplitData, order: Sequence[int]) -> None:
        self.split = split
        self.order = list(order)

    def __len__(self) -> int:
        return len(self.order)

    def __getitem__(self, i: int) -> dict[str, Any]:
        idx = self.order[i]
        label = self.split.datasets[idx] if self.split.datasets else "data"
        try:
            item = self.split.items[idx]
            if isinstance(item, _LazyItem):
                item = item.load()
            sample = _sequence_to_sample(item, label)
        except ScanTalkError as exc:
            return {"skip": str(exc), "index": idx, "dataset": label, "name": _item_name(self.split.items[idx], idx)}
        sample["index"] = idx
        return sample


class _LazyItem:
    """Position ``index`` of a lazy dataset; ``load()`` reads the Sequence (in a worker)."""

    __slots__ = ("dataset", "index")

    def __init__(self, dataset: Any, index: int) -> None:
        self.dataset = dataset
        self.index = index

    def load(self) -> Any:
        return self.dataset[self.index]


def _item_name(item: Any, idx: int) -> str:
    """A sequence's name for messages, without loading it."""
    if isinstance(item, _LazyItem):
        try:
            return str(item.dataset.names[item.index])
        except (AttributeError, IndexError, TypeError):
            return f"#{item.index}"
    name = getattr(item, "name", None)
    return str(name) if name is not None else f"#{idx}"


def _identity(item: Any) -> Any:
    """The DataLoader's collate function: one sequence per step, no batching."""
    return item


def load_dataset_splits(spec: DatasetSpec, max_sequences: int = 0) -> dict[str, Any]:
    """The train / val / test sequences of one configured dataset (lazy subsets).

    Opens the dataset with :func:`scantalk.data.datasets.open_dataset` and splits it with
    :mod:`scantalk.data.splits` (``spec.split`` empty = the dataset's default protocol;
    ``all`` = every sequence in train).

    Returns:
        ``{"train": ds, "val": ds, "test": ds}``: indexable datasets whose ``[i]`` loads a
        ``Sequence`` (and raises DataError naming the file on bad data); ``val`` / ``test``
        may be empty.

    Raises:
        DataError: a missing or inconsistent dataset, or an unknown protocol.
    """
    from scantalk.data.datasets import open_dataset
    from scantalk.data.splits import select_split_or_empty

    kwargs = dict(spec.options)
    if spec.name:
        kwargs["name"] = spec.name
    ds = open_dataset(spec.root, None if spec.kind == "auto" else spec.kind, check=spec.check, **kwargs)
    if spec.split == "all":
        out: dict[str, Any] = {"train": ds, "val": ds.subset([]), "test": ds.subset([])}
    else:
        protocol = spec.split or None
        out = {k: select_split_or_empty(ds, k, protocol) for k in ("train", "val", "test")}
    if max_sequences > 0:
        out = {k: (v.subset(v.names[:max_sequences]) if len(v) > max_sequences else v) for k, v in out.items()}
    return out


# ----------------------------------------------------------------------------------------------
# the trained module (what DDP wraps)


class StepModule(torch.nn.Module):
    """One training forward: neutral mesh + audio (or frozen features) -> vertices (T, V, 3).

    Wrapping this module (rather than calling the model's pieces directly) keeps DDP's
    gradient synchronisation working in every mode. ``frame_chunk > 0`` decodes the frames
    in chunks under activation checkpointing (same result, bounded activation memory).
    """

    def __init__(self, model: torch.nn.Module, frame_chunk: int = 0) -> None:
        super().__init__()
        self.model = model
        self.frame_chunk = int(frame_chunk)

    def forward(
        self,
        template: torch.Tensor,
        ops: Any,
        num_frames: int,
        waveform: torch.Tensor | None = None,
        features: torch.Tensor | None = None,
        frame_window: tuple[int, int] | None = None,
    ) -> torch.Tensor:
        """``template`` (V, 3), ``waveform`` (N,) or ``features`` (T, D) -> vertices (T, V, 3).

        ``frame_window = (a, b)`` decodes only frames a..b-1 (after the temporal module has
        seen every frame) and returns (b - a, V, 3).
        """
        model = self.model
        if features is not None:
            latent = model.audio_latent_from_features(features.unsqueeze(0))[0]
        else:
            latent = model.encode_audio(waveform.unsqueeze(0), num_frames)[0]
        if frame_window is not None:
            latent = latent[frame_window[0] : frame_window[1]]
        geometry = model.encode_mesh(template, ops)
        if self.frame_chunk and latent.shape[0] > self.frame_chunk and torch.is_grad_enabled():
            from torch.utils.checkpoint import checkpoint

            pieces = []
            for s in range(0, latent.shape[0], self.frame_chunk):
                pieces.append(
                    checkpoint(model.decode, geometry, latent[s : s + self.frame_chunk], ops, use_reentrant=False)
                )
            displacement = torch.cat(pieces, dim=0)
        else:
            displacement = model.decode(geometry, latent, ops)
        return template.unsqueeze(0) + displacement


# ----------------------------------------------------------------------------------------------
# results


@dataclass
class TrainResult:
    """What a finished (or stopped) run leaves behind.

    Attributes:
        out_dir: the run folder.
        epoch: epochs completed.
        step: optimiser steps done.
        best_metric: the best validation value (lower is better) or None.
        best_metric_name: which metric selected ``best``.
        last_checkpoint / best_checkpoint: checkpoint folders (None if not written).
        history: one dict per epoch (train loss, and validation numbers when validated).
        skipped: ``"dataset/sequence: reason"`` for every sequence that could not be used.
        shard_log: the sequence names this rank trained on, per epoch (for DDP checks).
    """

    out_dir: Path
    epoch: int
    step: int
    best_metric: float | None
    best_metric_name: str
    last_checkpoint: Path | None
    best_checkpoint: Path | None
    history: list[dict[str, Any]]
    skipped: list[str]
    shard_log: list[list[str]]


class _StopTraining(Exception):
    """Raised inside the loop when ``train.max_steps`` is reached."""


# ----------------------------------------------------------------------------------------------
# the trainer


class Trainer:
    """Trains a ScanTalk model as configured (see the module docstring).

    Args:
        cfg: the validated training config.
        out_dir: the run folder (checkpoints, logs).
        resume: continue from ``out_dir/checkpoints/last``.
        splits: pre-built ``{"train": SplitData, "val": SplitData}`` instead of reading
            ``cfg.data.datasets`` (used by tests and the Python API).
        masks: ``{dataset_label: (lip_idx | None, upper_idx | None)}`` overriding the
            configured mask files.
        step_callback: called as ``fn(trainer, step)`` after every optimiser step (rank 0 and
            others); raising from it stops the run like a crash.
    """

    def __init__(
        self,
        cfg: TrainConfig,
        out_dir: str | Path,
        *,
        resume: bool = False,
        splits: dict[str, SplitData] | None = None,
        masks: dict[str, tuple[np.ndarray | None, np.ndarray | None]] | None = None,
        step_callback: Callable[[Trainer, int], None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.out_dir = Path(out_dir)
        self.resume = resume
        self._given_splits = splits
        self._given_masks = masks or {}
        self.step_callback = step_callback
        self.info = DistInfo()
        self.device = torch.device("cpu")
        self._ops: dict[str, Any] = {}
        self._masks: dict[str, tuple[np.ndarray | None, np.ndarray | None]] = {}
        self._auto_masks: dict[str, tuple[np.ndarray | None, np.ndarray | None]] = {}
        self.epoch = 0
        self.pos_in_epoch = 0  # sequences of the current epoch already trained (this rank)
        self.step = 0  # optimiser steps
        self.micro_step = 0  # sequences trained (this rank)
        self.best_metric: float | None = None
        self.history: list[dict[str, Any]] = []
        self.skipped: list[str] = []
        self.shard_log: list[list[str]] = []
        self._epoch_sums: dict[str, float] = {}
        self._epoch_count = 0
        self._tb: Any = None
        self._csv_path = self.out_dir / "log.csv"

    # ---------------------------------------------------------------- setup

    @property
    def ckpt_dir(self) -> Path:
        return self.out_dir / "checkpoints"

    def _build_model(self) -> torch.nn.Module:
        from scantalk.nn.scantalk import ScanTalk, ScanTalkConfig

        if self.cfg.init_from:
            from scantalk.nn.checkpoint import load_model

            model = load_model(self.cfg.init_from)
        else:
            try:
                mcfg = ScanTalkConfig.from_dict(dict(self.cfg.model)) if hasattr(ScanTalkConfig, "from_dict") else ScanTalkConfig(**self.cfg.model)
            except (TypeError, ValueError) as exc:
                if isinstance(exc, ScanTalkError):
                    raise ConfigError(f"[model]: {exc}") from exc
                raise ConfigError(f"[model]: invalid ScanTalkConfig arguments: {exc}") from exc
            model = ScanTalk(mcfg)
        return model

    def _audio_encoder(self, model: torch.nn.Module) -> torch.nn.Module:
        enc = getattr(model, "audio_encoder", None)
        if not isinstance(enc, torch.nn.Module):
            raise ConfigError("train.frozen_encoder: the model has no audio_encoder module to freeze")
        return enc

    def _load_splits(self) -> dict[str, SplitData]:
        if self._given_splits is not None:
            return self._given_splits
        out = {k: SplitData([], []) for k in ("train", "val")}
        for spec in self.cfg.data.datasets:
            splits = load_dataset_splits(spec, self.cfg.data.max_sequences)
            for k in ("train", "val"):
                part = splits[k]
                out[k].items = list(out[k].items) + [_LazyItem(part, i) for i in range(len(part))]
                out[k].datasets += [spec.label] * len(part)
            if self.info.is_main:
                log.info("%s: %d train, %d val sequences (%s)", spec.label, len(splits["train"]), len(splits["val"]), spec.root)
        if not out["train"].items:
            names = ", ".join(f"{d.label} ({d.root})" for d in self.cfg.data.datasets)
            raise DataError(f"the training split is empty for {names}: check the roots and the split protocol")
        return out

    def _dataset_masks(self, label: str) -> tuple[np.ndarray | None, np.ndarray | None]:
        if label in self._given_masks:
            return self._given_masks[label]
        if label in self._masks:
            return self._masks[label]
        spec = next((d for d in self.cfg.data.datasets if d.label == label), None)
        lip = upper = None
        if spec is not None:
            from scantalk.geometry.regions import find_dataset_masks, read_vertex_mask

            lip_path, upper_path = spec.lip_mask or None, spec.upper_mask or None
            if lip_path is None or upper_path is None:
                found_lip, found_upper = find_dataset_masks(spec.root, spec.kind)
                lip_path = lip_path or found_lip
                upper_path = upper_path or found_upper
            lip = read_vertex_mask(lip_path) if lip_path else None
            upper = read_vertex_mask(upper_path) if upper_path else None
            if self.info.is_main and (lip_path or upper_path):
                log.info("%s: lip mask %s, upper-face mask %s", label, lip_path or "(derived)", upper_path or "(derived)")
        self._masks[label] = (lip, upper)
        return self._masks[label]

    def _masks_for(self, sample: dict[str, Any]) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Lip and upper-face vertex ids of a sample's topology (configured or derived)."""
        lip, upper = self._dataset_masks(sample["dataset"])
        V = sample["template"].shape[0]
        for arr, what in ((lip, "lip_mask"), (upper, "upper_mask")):
            if arr is not None and arr.size and int(arr.max()) >= V:
                raise DataError(
                    f"{sample['dataset']}: {what} has vertex id {int(arr.max())} but the sequence "
                    f"{sample['name']} has only {V} vertices (wrong mask file for this topology?)"
                )
        if lip is not None and upper is not None:
            return lip, upper
        key = f"{sample['dataset']}/{sample['topology']}/{V}"
        if key not in self._auto_masks:
            auto: tuple[np.ndarray | None, np.ndarray | None] = (None, None)
            if sample["faces"] is not None:
                try:
                    from scantalk.geometry.regions import lip_and_upper_regions

                    a_lip, a_up = lip_and_upper_regions(sample["template"].astype(np.float64), sample["faces"])
                    auto = (np.asarray(a_lip, dtype=np.int64), np.asarray(a_up, dtype=np.int64))
                    if self.info.is_main:
                        log.info("%s: no mask file given; lip/upper-face regions derived automatically", key)
                except (ImportError, ScanTalkError, ValueError) as exc:
                    log.warning("%s: cannot derive lip/upper-face regions (%s): LVE/FDD skipped", key, exc)
            self._auto_masks[key] = auto
        a_lip, a_up = self._auto_masks[key]
        return (lip if lip is not None else a_lip), (upper if upper is not None else a_up)

    def operators_for(self, sample: dict[str, Any]) -> Any:
        """Torch operators of a sample's neutral mesh, computed once per neutral (cached)."""
        template, faces = sample["template"], sample["faces"]
        key = f"{sample['topology']}:{_array_sha(template, faces if faces is not None else np.zeros(0))}"
        ops = self._ops.get(key)
        if ops is None:
            from scantalk.geometry.cache import get_operators
            from scantalk.nn.diffusion_net import TorchOperators

            mc = self.model.config
            surf = get_operators(
                template.astype(np.float64),
                faces,
                int(mc.k_eig),
                method=mc.operator_method,
                eps_mode=mc.eps_mode,
                cache_dir=self.cfg.operators.cache_dir or None,
            )
            ops = TorchOperators.from_surface(surf, device=self.device, dtype=torch.float32)
            self._ops[key] = ops
        return ops

    # ---------------------------------------------------------------- logging

    def _log_rows(self, rows: list[dict[str, Any]]) -> None:
        if not self.info.is_main or not rows:
            return
        new = not self._csv_path.exists()
        self._csv_path.parent.mkdir(parents=True, exist_ok=True)
        with self._csv_path.open("a", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=["time", "epoch", "step", "split", "dataset", "sequence", "key", "value"])
            if new:
                w.writeheader()
            for r in rows:
                w.writerow(r)
        if self._tb is not None:
            for r in rows:
                tag = f"{r['split']}/{r['key']}" if not r["dataset"] else f"{r['split']}/{r['dataset']}/{r['key']}"
                self._tb.add_scalar(tag, float(r["value"]), int(r["step"]))

    def _rows(self, split: str, values: dict[str, float], *, dataset: str = "", sequence: str = "") -> list[dict[str, Any]]:
        now = f"{time.time():.3f}"
        return [
            {"time": now, "epoch": self.epoch, "step": self.step, "split": split, "dataset": dataset,
             "sequence": sequence, "key": k, "value": repr(float(v))}
            for k, v in values.items()
        ]

    def _truncate_log(self) -> None:
        """On resume, drop log rows written after the checkpoint (they will be redone)."""
        if not self.info.is_main or not self._csv_path.exists():
            return
        with self._csv_path.open("r", newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
        def keep_row(r: dict[str, str]) -> bool:
            if int(r["step"]) > self.step:
                return False
            return r["split"] == "train" or int(r["epoch"]) <= self.epoch

        keep = [r for r in rows if keep_row(r)]
        if len(keep) == len(rows):
            return
        fields = ["time", "epoch", "step", "split", "dataset", "sequence", "key", "value"]
        tmp = self._csv_path.with_suffix(".csv.tmp")
        with tmp.open("w", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=fields)
            w.writeheader()
            w.writerows(keep)
        os.replace(tmp, self._csv_path)

    # ---------------------------------------------------------------- checkpoints

    def _state_payload(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        tensors: dict[str, torch.Tensor] = {}
        scalars: dict[str, Any] = {}
        opt = self.optimizer.state_dict()
        for pid, st in opt["state"].items():
            for k, v in st.items():
                if isinstance(v, torch.Tensor):
                    tensors[f"optimizer.state.{pid}.{k}"] = v.detach().cpu().contiguous()
                else:
                    scalars.setdefault(str(pid), {})[k] = v
        tensors["rng.torch"] = torch.get_rng_state()
        if torch.cuda.is_available():
            for i, s in enumerate(torch.cuda.get_rng_state_all()):
                tensors[f"rng.cuda.{i}"] = s
        np_state = np.random.get_state()
        meta = {
            "format": "scantalk-trainer-state",
            "version": TRAINER_STATE_VERSION,
            "epoch": self.epoch,
            "pos_in_epoch": self.pos_in_epoch,
            "step": self.step,
            "micro_step": self.micro_step,
            "world_size": self.info.world_size,
            "best_metric": self.best_metric,
            "best_metric_name": self.cfg.train.best_metric,
            "history": self.history,
            "skipped": self.skipped,
            "epoch_sums": self._epoch_sums,
            "epoch_count": self._epoch_count,
            "optimizer": {"param_groups": opt["param_groups"], "scalars": scalars},
            "rng": {
                "python": _py_rng_to_json(random.getstate()),
                "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
            },
            "config_sha256": hashlib.sha256(json.dumps(config_to_dict(self.cfg), sort_keys=True).encode()).hexdigest(),
            "saved_at": time.time(),
        }
        return tensors, meta

    def _write_checkpoint(self, name: str, *, with_state: bool) -> Path:
        """Write ``checkpoints/<name>`` atomically (rank 0)."""
        from scantalk.nn.checkpoint import save_checkpoint

        self.ckpt_dir.mkdir(parents=True, exist_ok=True)
        target = self.ckpt_dir / name
        tmp = Path(tempfile.mkdtemp(prefix=f".{name}.tmp-", dir=self.ckpt_dir))
        try:
            save_checkpoint(self.model, tmp, None, extra={"training": self._provenance(name)})
            tensors, meta = self._state_payload()
            if with_state:
                save_file(tensors, str(tmp / "trainer_state.safetensors"))
            else:
                meta = {k: meta[k] for k in ("format", "version", "epoch", "step", "best_metric", "best_metric_name", "config_sha256", "saved_at")}
            _atomic_write_text(tmp / "trainer_state.json", json.dumps(meta, indent=1))
            _swap_in_directory(tmp, target)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return target

    def save_last(self) -> None:
        """Write the resumable ``last`` checkpoint (rank 0; all ranks synchronise)."""
        if self.info.is_main:
            self._write_checkpoint("last", with_state=True)
        barrier(self.info)

    def _provenance(self, which: str) -> dict[str, Any]:
        """Training facts stored in the checkpoint's config.json (``extra.training``)."""
        return {
            "checkpoint": which,
            "epoch": self.epoch,
            "step": self.step,
            "datasets": [{"name": d.label, "kind": d.kind, "split": d.split or "default"} for d in self.cfg.data.datasets],
            "best_metric": self.best_metric,
            "best_metric_name": self.cfg.train.best_metric,
            "frozen_encoder": self.cfg.train.frozen_encoder,
            "loss": dataclasses.asdict(self.cfg.loss),
            "world_size": self.info.world_size,
        }

    def _load_last(self) -> bool:
        path = _existing_checkpoint(self.ckpt_dir / "last")
        if path is None:
            return False
        try:
            meta = json.loads((path / "trainer_state.json").read_text(encoding="utf-8"))
            tensors = load_file(str(path / "trainer_state.safetensors"))
            weights = load_file(str(path / "model.safetensors"))
        except (OSError, ValueError, json.JSONDecodeError, RuntimeError) as exc:
            raise CheckpointError(f"{path}: the last checkpoint cannot be read ({exc}); remove it or start without --resume") from exc
        if meta.get("format") != "scantalk-trainer-state":
            raise CheckpointError(f"{path / 'trainer_state.json'}: not a scantalk trainer state")
        if int(meta.get("world_size", 1)) != self.info.world_size:
            raise CheckpointError(
                f"{path}: saved by a run with {meta.get('world_size')} processes, resuming with "
                f"{self.info.world_size}: resume with the same number of processes"
            )
        cfg_sha = hashlib.sha256(json.dumps(config_to_dict(self.cfg), sort_keys=True).encode()).hexdigest()
        if meta.get("config_sha256") != cfg_sha and self.info.is_main:
            log.warning("%s: the config changed since this checkpoint was written; resuming anyway", path)
        try:
            self.model.load_state_dict(weights, strict=True)
        except RuntimeError as exc:
            raise CheckpointError(f"{path / 'model.safetensors'}: does not match the configured model: {exc}") from exc
        state: dict[int, dict[str, Any]] = {}
        for k, v in tensors.items():
            if k.startswith("optimizer.state."):
                _, _, pid, name = k.split(".", 3)
                state.setdefault(int(pid), {})[name] = v
        for pid, sc in meta["optimizer"]["scalars"].items():
            state.setdefault(int(pid), {}).update(sc)
        groups = meta["optimizer"]["param_groups"]
        for g in groups:
            if "betas" in g:
                g["betas"] = tuple(g["betas"])
        self.optimizer.load_state_dict({"state": state, "param_groups": groups})
        self.epoch = int(meta["epoch"])
        self.pos_in_epoch = int(meta["pos_in_epoch"])
        self.step = int(meta["step"])
        self.micro_step = int(meta["micro_step"])
        self.best_metric = meta.get("best_metric")
        self.history = list(meta.get("history", []))
        self.skipped = list(meta.get("skipped", []))
        self._epoch_sums = {k: float(v) for k, v in dict(meta.get("epoch_sums", {})).items()}
        self._epoch_count = int(meta.get("epoch_count", 0))
        torch.set_rng_state(tensors["rng.torch"])
        if torch.cuda.is_available():
            cuda = [tensors[k] for k in sorted(tensors) if k.startswith("rng.cuda.")]
            if len(cuda) == torch.cuda.device_count():
                torch.cuda.set_rng_state_all(cuda)
        random.setstate(_py_rng_from_json(meta["rng"]["python"]))
        n = meta["rng"]["numpy"]
        np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))
        if self.info.is_main:
            log.info("resumed from %s: epoch %d, %d sequences into it, step %d", path, self.epoch, self.pos_in_epoch, self.step)
        return True

    # ---------------------------------------------------------------- steps

    def _prepare(self, sample: dict[str, Any], feature_cache: Any) -> dict[str, Any]:
        ops = self.operators_for(sample)
        T = sample["vertices"].shape[0]
        inputs: dict[str, Any] = {
            "template": torch.from_numpy(sample["template"]).to(self.device),
            "ops": ops,
            "num_frames": int(T),
        }
        if feature_cache is not None:
            inputs["features"] = feature_cache.get(sample["audio"], T).to(self.device)
        else:
            inputs["waveform"] = torch.from_numpy(sample["audio"]).to(self.device)
        target = torch.from_numpy(sample["vertices"]).to(self.device)
        return {"inputs": inputs, "target": target}

    def _loss(self, pred: torch.Tensor, target: torch.Tensor, sample: dict[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        lip = None
        if self.cfg.loss.lip > 0 or self.cfg.loss.lip_gap > 0:
            lip_np, _ = self._masks_for(sample)
            lip = None if lip_np is None else torch.as_tensor(lip_np, dtype=torch.long, device=pred.device)
        T = min(pred.shape[0], target.shape[0])
        template = torch.as_tensor(sample["template"], device=pred.device)
        return scantalk_loss(pred[:T], target[:T], self.cfg.loss, lip, template)

    def _loader(self, split: SplitData, order: Sequence[int], epoch: int) -> torch.utils.data.DataLoader:
        nw = self.cfg.data.num_workers
        g = torch.Generator()
        g.manual_seed(self.cfg.train.seed * 1000 + epoch)
        return torch.utils.data.DataLoader(
            _SequenceDataset(split, order),
            batch_size=None,
            shuffle=False,
            num_workers=nw,
            collate_fn=_identity,
            generator=g,
            persistent_workers=False,
            prefetch_factor=2 if nw > 0 else None,
        )

    def _train_epoch(self, splits: dict[str, SplitData], feature_cache: Any) -> dict[str, float]:
        cfg = self.cfg
        train = splits["train"]
        order = shard_indices(len(train.items), self.info, epoch=self.epoch, seed=cfg.train.seed, shuffle=cfg.data.shuffle)
        self.shard_log.append([])
        start = self.pos_in_epoch
        remaining = order[start:]
        loader = self._loader(train, remaining, self.epoch)
        acc = cfg.optim.accumulate
        self.train_module.train()
        # partial sums of this epoch (restored on resume, so the epoch mean is exact)
        if start == 0:
            self._epoch_sums, self._epoch_count = {}, 0
        sums = self._epoch_sums
        last_good: dict[str, Any] | None = None
        bar = None
        if cfg.train.progress and self.info.is_main:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(order), initial=start, desc=f"epoch {self.epoch + 1}/{cfg.train.epochs}", unit="seq", leave=False)
        pending = 0  # micro-steps whose gradients wait for the next optimiser step
        for sample in loader:
            weight = 1.0
            boundary = (self.pos_in_epoch + 1) % acc == 0 or self.pos_in_epoch + 1 == len(order)
            if "skip" in sample:
                msg = f"{sample['dataset']}/{sample['name']}: {sample['skip']}"
                if msg not in self.skipped:
                    self.skipped.append(msg)
                    log.warning("skipping a sequence: %s", msg)
                if not self.info.distributed:
                    self.pos_in_epoch += 1
                    self.micro_step += 1
                    if bar is not None:
                        bar.update(1)
                    if boundary and pending:
                        pending = 0
                        self._optimizer_step()
                        self._after_step()
                    continue
                if last_good is None:
                    raise DataError(f"cannot continue the distributed step: {msg}")
                sample, weight = last_good, 0.0  # keep the collectives in step, contribute nothing
            else:
                last_good = sample
                self.shard_log[-1].append(f"{sample['dataset']}/{sample['name']}")
            seed_everything(_step_seed(cfg.train.seed, self.info.rank, self.micro_step))
            batch = self._prepare(sample, feature_cache)
            k = cfg.train.decode_frames
            n_frames = min(batch["inputs"]["num_frames"], batch["target"].shape[0])
            if k and n_frames > k:
                a = int(torch.randint(0, n_frames - k + 1, (1,)).item())
                batch["inputs"]["frame_window"] = (a, a + k)
                batch["target"] = batch["target"][a : a + k]
            sync = nullcontext() if (boundary or not self.info.distributed) else self.train_module.no_sync()
            with sync:
                pred = self.train_module(**batch["inputs"])
                loss, parts = self._loss(pred, batch["target"], sample)
                (loss * (weight / acc)).backward()
            pending += 1
            if weight > 0:
                for k, v in parts.items():
                    sums[k] = sums.get(k, 0.0) + v
                self._epoch_count += 1
            self.pos_in_epoch += 1
            self.micro_step += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{parts['loss']:.3g}")
            if boundary:
                pending = 0
                gnorm = self._optimizer_step()
                if weight > 0:
                    self._log_rows(self._rows("train", {**parts, "grad_norm": gnorm, "lr": cfg.optim.lr},
                                              dataset=sample["dataset"], sequence=sample["name"]))
                self._after_step()
        if bar is not None:
            bar.close()
        mean = {k: v / max(self._epoch_count, 1) for k, v in sums.items()}
        mean["sequences"] = float(self._epoch_count)
        return all_reduce_mean(mean, self.info, self.device)

    def _optimizer_step(self) -> float:
        """Clip (AFTER backward), step, zero the gradients; returns the norm before clipping.

        A non-finite gradient norm (identical on every rank, since gradients are averaged)
        skips the update on every rank.
        """
        clip = self.cfg.optim.grad_clip
        gnorm = float(torch.nn.utils.clip_grad_norm_(self.trainable, clip if clip > 0 else float("inf")))
        if math.isfinite(gnorm):
            self.optimizer.step()
        else:
            log.warning("step %d: non-finite gradient norm; the update is skipped", self.step + 1)
        self.optimizer.zero_grad(set_to_none=True)
        self.step += 1
        return gnorm

    def _after_step(self) -> None:
        """Callbacks, periodic checkpoint and ``max_steps`` after an optimiser step."""
        if self.step_callback is not None:
            self.step_callback(self, self.step)
        every = self.cfg.train.save_every_steps
        if every and self.step % every == 0:
            self.save_last()
        if self.cfg.train.max_steps and self.step >= self.cfg.train.max_steps:
            raise _StopTraining

    # ---------------------------------------------------------------- validation

    @torch.no_grad()
    def validate(self, split: SplitData, feature_cache: Any = None) -> dict[str, float]:
        """Loss and LVE / MVE / FDD on a split (rank 0 runs it; returns {} elsewhere)."""
        if not self.info.is_main or not split.items:
            return {}
        model = self.model
        step_module = StepModule(model, 0)
        model.eval()
        per_ds: dict[str, dict[str, list[Any]]] = {}
        sums: dict[str, float] = {}
        n = 0
        loader = self._loader(split, range(len(split.items)), 10_000 + self.epoch)
        for sample in loader:
            if "skip" in sample:
                msg = f"{sample['dataset']}/{sample['name']}: {sample['skip']}"
                if msg not in self.skipped:
                    self.skipped.append(msg)
                    log.warning("skipping a validation sequence: %s", msg)
                continue
            batch = self._prepare(sample, feature_cache)
            pred = step_module(**batch["inputs"])
            _, parts = self._loss(pred, batch["target"], sample)
            for k, v in parts.items():
                sums[k] = sums.get(k, 0.0) + v
            n += 1
            d = per_ds.setdefault(sample["dataset"], {"pred": [], "gt": [], "tpl": [], "samples": []})
            d["pred"].append(pred.cpu().numpy())
            d["gt"].append(sample["vertices"])
            d["tpl"].append(sample["template"])
            d["samples"].append(sample)
        model.train()
        out = {f"val_{k}": v / max(n, 1) for k, v in sums.items()}
        lves, mves = [], []
        for label, d in per_ds.items():
            masks = [self._masks_for(smp) for smp in d["samples"]]
            metrics = self._metrics(d, masks)
            for k, v in metrics.items():
                out[f"{label}/{k}"] = v
            if "lve" in metrics:
                lves.append(metrics["lve"])
            if "mve" in metrics:
                mves.append(metrics["mve"])
            if self.cfg.train.keep_last_val_predictions:
                pdir = self.out_dir / "predictions"
                pdir.mkdir(parents=True, exist_ok=True)
                for s, p in zip(d["samples"], d["pred"]):
                    np.save(pdir / f"val_{label}_{s['name']}.npy", p.astype(np.float32))
        if lves and len(lves) == len(per_ds):
            out["lve"] = float(np.mean(lves))
        if mves and len(mves) == len(per_ds):
            out["mve"] = float(np.mean(mves))
        return out

    def _metrics(self, d: dict[str, list[Any]], masks: list[tuple[np.ndarray | None, np.ndarray | None]]) -> dict[str, float]:
        """LVE / MVE / FDD of one dataset's validation predictions (MVE only without masks)."""
        from scantalk.evaluate.metrics import compute_metrics

        if any(lip is None or upper is None for lip, upper in masks):
            # MVE needs no mask: mean L2 error over vertices and frames, as compute_metrics.
            errs = []
            for p, g in zip(d["pred"], d["gt"]):
                T = min(len(p), len(g))
                errs.append(np.linalg.norm(p[:T].astype(np.float64) - g[:T], axis=-1).reshape(-1))
            return {"mve": float(np.concatenate(errs).mean())}
        res = compute_metrics(d["pred"], d["gt"], d["tpl"], [m[0] for m in masks], [m[1] for m in masks])
        return {k: float(v) for k, v in res.items() if isinstance(v, (int, float, np.floating, np.integer))}

    # ---------------------------------------------------------------- main loop

    def fit(self) -> TrainResult:
        """Run (or continue) the training; returns the :class:`TrainResult`."""
        cfg = self.cfg
        self.device = select_device(cfg.train.device)
        self.info = init_distributed(self.device)
        self.device = select_device(cfg.train.device, self.info)
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)
        try:
            return self._fit()
        finally:
            if self._tb is not None:
                self._tb.close()
            shutdown_distributed(self.info)

    def _fit(self) -> TrainResult:
        cfg = self.cfg
        if cfg.train.deterministic:
            torch.use_deterministic_algorithms(True)
        seed_everything(cfg.train.seed)  # same initial weights on every rank
        self.model = self._build_model().to(self.device)
        feature_cache = None
        if cfg.train.frozen_encoder:
            from scantalk.train.features import FeatureCache

            enc = self._audio_encoder(self.model)
            enc.requires_grad_(False)
            enc_cfg = getattr(enc, "audio_config", None)
            cache_dir = Path(cfg.train.feature_cache) if cfg.train.feature_cache else self.out_dir / "features"
            feature_cache = FeatureCache(cache_dir, enc, enc_cfg, self.device)
        self.trainable = [p for p in self.model.parameters() if p.requires_grad]
        if not self.trainable:
            raise ConfigError("the model has no trainable parameter")
        self.optimizer = torch.optim.Adam(
            self.trainable, lr=cfg.optim.lr, betas=tuple(cfg.optim.betas), weight_decay=cfg.optim.weight_decay
        )
        resumed = False
        if self.resume:
            resumed = self._load_last()
            if not resumed and self.info.is_main:
                log.warning("--resume: no checkpoint in %s; starting from scratch", self.ckpt_dir)
        elif _existing_checkpoint(self.ckpt_dir / "last") is not None:
            raise ConfigError(
                f"{self.out_dir} already holds a training run: continue it with --resume, or choose another --out"
            )
        step_module = StepModule(self.model, cfg.optim.frame_chunk)
        self.train_module = wrap_model(step_module, self.info, self.device, find_unused_parameters=cfg.train.find_unused_parameters)
        if self.info.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            if self.ckpt_dir.is_dir():  # leftovers of a save interrupted by a kill
                for stale in self.ckpt_dir.glob(".*.tmp-*"):
                    shutil.rmtree(stale, ignore_errors=True)
            _atomic_write_text(self.out_dir / "train_config.json", json.dumps(config_to_dict(cfg), indent=1))
            if resumed:
                self._truncate_log()
            elif self._csv_path.exists():  # a run that crashed before its first checkpoint: start afresh
                os.replace(self._csv_path, self._csv_path.with_suffix(".csv.prev"))
            if cfg.train.tensorboard:
                try:
                    from torch.utils.tensorboard import SummaryWriter

                    self._tb = SummaryWriter(str(self.out_dir / "tensorboard"))
                except ImportError:
                    self._tb = None
        splits = self._load_splits()
        if "val" not in splits:
            splits["val"] = SplitData([], [])
        if self.info.is_main:
            log.info("training on %d sequences (%d val), %d process(es), device %s",
                     len(splits["train"].items), len(splits["val"].items), self.info.world_size, self.device)
        stopped = False
        try:
            while self.epoch < cfg.train.epochs:
                t0 = time.time()
                train_stats = self._train_epoch(splits, feature_cache)
                record: dict[str, Any] = {"epoch": self.epoch + 1, "step": self.step, "time_s": time.time() - t0,
                                          **{f"train_{k}": v for k, v in train_stats.items()}}
                self.epoch += 1
                self.pos_in_epoch = 0
                self._log_rows(self._rows("train_epoch", {k: v for k, v in record.items() if k not in ("epoch", "step")}))
                if cfg.train.val_every and self.epoch % cfg.train.val_every == 0 and splits["val"].items:
                    val = self.validate(splits["val"], feature_cache)
                    record.update(val)
                    if self.info.is_main and val:
                        self._log_rows(self._rows("val", val))
                        self._maybe_save_best(val)
                    barrier(self.info)
                self.history.append(record)
                if self.info.is_main:
                    log.info("epoch %d: %s", self.epoch, ", ".join(f"{k} {v:.4g}" for k, v in record.items()
                                                                  if isinstance(v, float) and "/" not in k))
                self.save_last()
        except _StopTraining:
            stopped = True
            self.save_last()
        last = self.ckpt_dir / "last"
        best = self.ckpt_dir / "best"
        result = TrainResult(
            out_dir=self.out_dir,
            epoch=self.epoch,
            step=self.step,
            best_metric=self.best_metric,
            best_metric_name=self.cfg.train.best_metric,
            last_checkpoint=last if last.exists() else None,
            best_checkpoint=best if best.exists() else None,
            history=self.history,
            skipped=self.skipped,
            shard_log=self.shard_log,
        )
        rank_dir = self.out_dir / "ranks"
        rank_dir.mkdir(parents=True, exist_ok=True)
        _atomic_write_text(
            rank_dir / f"rank{self.info.rank}.json",
            json.dumps({"rank": self.info.rank, "world_size": self.info.world_size, "step": self.step,
                        "state_dict_sha256": state_dict_sha256(self.model), "sequences_per_epoch": self.shard_log}, indent=1),
        )
        if self.info.is_main:
            summary = {
                "epoch": self.epoch, "step": self.step, "stopped_by_max_steps": stopped,
                "best_metric": self.best_metric, "best_metric_name": self.cfg.train.best_metric,
                "last_checkpoint": str(result.last_checkpoint) if result.last_checkpoint else None,
                "best_checkpoint": str(result.best_checkpoint) if result.best_checkpoint else None,
                "skipped": self.skipped, "history": self.history,
                "world_size": self.info.world_size,
            }
            _atomic_write_text(self.out_dir / "summary.json", json.dumps(summary, indent=1, default=float))
        return result

    def _maybe_save_best(self, val: dict[str, float]) -> None:
        name = self.cfg.train.best_metric
        value = val.get(name)
        if value is None:
            value = val.get("val_loss")
        if value is None or not math.isfinite(value):
            return
        if self.best_metric is None or value < self.best_metric:
            self.best_metric = float(value)
            self._write_checkpoint("best", with_state=False)


def state_dict_sha256(model: torch.nn.Module) -> str:
    """SHA-256 of every tensor of ``model.state_dict()`` (names, shapes, bytes), sorted by name."""
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(name.encode() + str(tuple(t.shape)).encode() + str(t.dtype).encode())
        if t.numel():
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _py_rng_to_json(state: tuple[Any, ...]) -> list[Any]:
    version, internal, gauss = state
    return [version, list(internal), gauss]


def _py_rng_from_json(data: list[Any]) -> tuple[Any, ...]:
    return (data[0], tuple(data[1]), data[2])


def train(
    cfg: TrainConfig,
    out_dir: str | Path,
    *,
    resume: bool = False,
    splits: dict[str, SplitData] | None = None,
    masks: dict[str, tuple[np.ndarray | None, np.ndarray | None]] | None = None,
    step_callback: Callable[[Trainer, int], None] | None = None,
) -> TrainResult:
    """Train as configured (see :class:`Trainer`); the one-call Python API."""
    return Trainer(cfg, out_dir, resume=resume, splits=splits, masks=masks, step_callback=step_callback).fit()
