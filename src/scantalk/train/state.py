"""The trainer's state and resume: checkpoints ``OUT/checkpoints/{last,best}`` written atomically
(:func:`scantalk.atomic.atomic_dir`), the resumable state (optimiser tensors, RNG states, loop
position) and its restoration.

Layout of a checkpoint folder: ``config.json`` + ``model.safetensors`` (our model format,
:func:`scantalk.nn.checkpoint.load_model`), ``trainer_state.json`` (epoch, position in the epoch,
step, best metric, numpy / python RNG states, history) and, for ``last``,
``trainer_state.safetensors`` (optimiser tensors, torch RNG states).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import random
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from scantalk.atomic import atomic_dir, atomic_write_text
from scantalk.errors import CheckpointError
from scantalk.nn.checkpoint import save_checkpoint
from scantalk.train.config import config_to_dict
from scantalk.train.data import SplitData, item_name
from scantalk.train.distributed import barrier
from scantalk.train.runlog import RunLog

if TYPE_CHECKING:  # the trainer imports this module
    from scantalk.train.trainer import Trainer

__all__ = ["TRAINER_STATE_VERSION", "existing_checkpoint", "write_checkpoint", "load_last", "trainer_state",
           "state_dict_sha256", "val_split_sha256", "selection_value", "maybe_save_best", "reselect_best"]

log = logging.getLogger(__name__)

TRAINER_STATE_VERSION = 1


def existing_checkpoint(target: Path) -> Path | None:
    """``target`` if it is complete, else ``target.old`` if that is complete, else None."""
    for cand in (target, target.with_name(target.name + ".old")):
        if (cand / "trainer_state.json").is_file() and (cand / "model.safetensors").is_file():
            return cand
    return None


def trainer_state(trainer: Trainer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The resumable state: (tensors for safetensors, JSON-serialisable facts)."""
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, Any] = {}
    opt = trainer.optimizer.state_dict()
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
        "epoch": trainer.epoch,
        "pos_in_epoch": trainer.pos_in_epoch,
        "step": trainer.step,
        "micro_step": trainer.micro_step,
        "world_size": trainer.info.world_size,
        "best_metric": trainer.best_metric,
        "best_metric_name": trainer.cfg.train.best_metric,
        "val_split_sha256": trainer.val_split_sha256,
        "history": trainer.history,
        "skipped": trainer.skipped,
        "epoch_sums": trainer.epoch_sums,
        "epoch_count": trainer.epoch_count,
        "optimizer": {"param_groups": opt["param_groups"], "scalars": scalars},
        "rng": {
            "python": py_rng_to_json(random.getstate()),
            "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
        },
        "config_sha256": hashlib.sha256(json.dumps(config_to_dict(trainer.cfg), sort_keys=True).encode()).hexdigest(),
        "saved_at": time.time(),
    }
    return tensors, meta


def write_checkpoint(trainer: Trainer, name: str, *, with_state: bool) -> Path:
    """Write ``checkpoints/<name>`` atomically (rank 0)."""
    trainer.ckpt_dir.mkdir(parents=True, exist_ok=True)
    target = trainer.ckpt_dir / name
    # ``target.old`` holds the previous checkpoint during the swap: readers fall back to it
    # (:func:`existing_checkpoint`) after a crash between the two renames.
    with atomic_dir(target, old=target.with_name(target.name + ".old")) as tmp:
        save_checkpoint(trainer.model, tmp, None, extra={"training": provenance(trainer, name)})
        tensors, meta = trainer_state(trainer)
        if with_state:
            save_file(tensors, str(tmp / "trainer_state.safetensors"))
        else:
            meta = {k: meta[k] for k in ("format", "version", "epoch", "step", "best_metric", "best_metric_name",
                                         "val_split_sha256", "config_sha256", "saved_at")}
        atomic_write_text(tmp / "trainer_state.json", json.dumps(meta, indent=1), fsync=True)
    return target


def provenance(trainer: Trainer, which: str) -> dict[str, Any]:
    """Training facts stored in the checkpoint's config.json (``extra.training``)."""
    return {
        "checkpoint": which,
        "epoch": trainer.epoch,
        "step": trainer.step,
        "datasets": [{"name": d.label, "kind": d.kind, "split": d.split or "default"} for d in trainer.cfg.data.datasets],
        "best_metric": trainer.best_metric,
        "best_metric_name": trainer.cfg.train.best_metric,
        "frozen_encoder": trainer.cfg.train.frozen_encoder,
        "loss": dataclasses.asdict(trainer.cfg.loss),
        "world_size": trainer.info.world_size,
    }


def load_last(trainer: Trainer) -> bool:
    """Restore model, optimiser, RNG states and the loop position from ``checkpoints/last``; False if none."""
    path = existing_checkpoint(trainer.ckpt_dir / "last")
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
    if int(meta.get("world_size", 1)) != trainer.info.world_size:
        raise CheckpointError(
            f"{path}: saved by a run with {meta.get('world_size')} processes, resuming with "
            f"{trainer.info.world_size}: resume with the same number of processes"
        )
    cfg_sha = hashlib.sha256(json.dumps(config_to_dict(trainer.cfg), sort_keys=True).encode()).hexdigest()
    if meta.get("config_sha256") != cfg_sha and trainer.info.is_main:
        log.warning("%s: the config changed since this checkpoint was written; resuming anyway", path)
    try:
        trainer.model.load_state_dict(weights, strict=True)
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
    trainer.optimizer.load_state_dict({"state": state, "param_groups": groups})
    trainer.epoch = int(meta["epoch"])
    trainer.pos_in_epoch = int(meta["pos_in_epoch"])
    trainer.step = int(meta["step"])
    trainer.micro_step = int(meta["micro_step"])
    trainer.best_metric = meta.get("best_metric")
    if meta.get("best_metric_name", trainer.cfg.train.best_metric) != trainer.cfg.train.best_metric:
        # a value of another metric cannot be compared with the new one: the next validation sets it
        log.warning("%s: best checkpoint was selected by %s, the config now selects by %s: the next validation "
                    "starts the new record", path, meta.get("best_metric_name"), trainer.cfg.train.best_metric)
        trainer.best_metric = None
    trainer.resumed_val_split_sha256 = meta.get("val_split_sha256")
    trainer.history = list(meta.get("history", []))
    trainer.skipped = list(meta.get("skipped", []))
    trainer.epoch_sums = {k: float(v) for k, v in dict(meta.get("epoch_sums", {})).items()}
    trainer.epoch_count = int(meta.get("epoch_count", 0))
    torch.set_rng_state(tensors["rng.torch"])
    if torch.cuda.is_available():
        cuda = [tensors[k] for k in sorted(tensors) if k.startswith("rng.cuda.")]
        if len(cuda) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda)
    random.setstate(py_rng_from_json(meta["rng"]["python"]))
    n = meta["rng"]["numpy"]
    np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    if trainer.info.is_main:
        log.info("resumed from %s: epoch %d, %d sequences into it, step %d", path, trainer.epoch, trainer.pos_in_epoch, trainer.step)
    return True


def val_split_sha256(split: SplitData) -> str:
    """The identity of a validation split: SHA-256 of each item's dataset label and sequence name."""
    names = [[label, item_name(item, i)] for i, (item, label) in enumerate(zip(split.items, split.datasets))]
    return hashlib.sha256(json.dumps(names).encode()).hexdigest()


def selection_value(trainer: Trainer, val: dict[str, float]) -> float | None:
    """The value of ``train.best_metric`` (else ``val_loss``) in a validation result; None if absent or not finite."""
    value = val.get(trainer.cfg.train.best_metric, val.get("val_loss"))
    return float(value) if value is not None and math.isfinite(value) else None


def maybe_save_best(trainer: Trainer, val: dict[str, float]) -> None:
    """Write ``checkpoints/best`` when ``val`` beats the record (rank 0)."""
    value = selection_value(trainer, val)
    if value is not None and (trainer.best_metric is None or value < trainer.best_metric):
        trainer.best_metric = value
        write_checkpoint(trainer, "best", with_state=False)


def reselect_best(trainer: Trainer, val: SplitData, feature_cache: Any = None) -> None:
    """Re-choose ``best`` after resuming on another validation split than the one it was chosen on
    (a dataset added, sequences changed): the resumed weights and the best checkpoint's are scored on
    this split, their rows logged at their own steps, and the better one is ``best`` with its value
    on this split as the record, so later epochs compare like with like (rank 0 scores; all ranks
    synchronise)."""
    if trainer.info.is_main:
        _reselect_best(trainer, val, feature_cache)
    barrier(trainer.info)


def _reselect_best(trainer: Trainer, val: SplitData, feature_cache: Any) -> None:
    resumed = trainer.validate(val, feature_cache)
    trainer.log.write(trainer._rows("val", resumed))
    current = selection_value(trainer, resumed)
    best_path = existing_checkpoint(trainer.ckpt_dir / "best")
    meta = json.loads((best_path / "trainer_state.json").read_text(encoding="utf-8")) if best_path else {}
    if best_path is None:
        best = None
    elif int(meta.get("step", -1)) == trainer.step:
        best = current  # the resumed weights are the best checkpoint's
    else:
        own = {k: v.detach().clone() for k, v in trainer.model.state_dict().items()}
        trainer.model.load_state_dict(load_file(str(best_path / "model.safetensors")), strict=True)
        scored = trainer.validate(val, feature_cache)
        trainer.model.load_state_dict(own, strict=True)
        trainer.log.write(RunLog.rows("val", scored, epoch=int(meta.get("epoch", 0)), step=int(meta.get("step", 0))))
        best = selection_value(trainer, scored)
    log.info("validation split changed since the last checkpoint: best %s, resumed %s on the new one", best, current)
    if best is not None and (current is None or best <= current):
        trainer.best_metric = best
        meta.update(best_metric=best, val_split_sha256=trainer.val_split_sha256)
        atomic_write_text(best_path / "trainer_state.json", json.dumps(meta, indent=1), fsync=True)
    else:
        trainer.best_metric = current
        if current is not None:
            write_checkpoint(trainer, "best", with_state=False)


def state_dict_sha256(model: torch.nn.Module) -> str:
    """SHA-256 of every tensor of ``model.state_dict()`` (names, shapes, bytes), sorted by name."""
    h = hashlib.sha256()
    for name, t in sorted(model.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(name.encode() + str(tuple(t.shape)).encode() + str(t.dtype).encode())
        if t.numel():
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def py_rng_to_json(state: tuple[Any, ...]) -> list[Any]:
    version, internal, gauss = state
    return [version, list(internal), gauss]


def py_rng_from_json(data: list[Any]) -> tuple[Any, ...]:
    return (data[0], tuple(data[1]), data[2])
