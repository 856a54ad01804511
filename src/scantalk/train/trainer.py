"""The ScanTalk trainer: one code path for a single process and for ``torchrun`` DDP.

What one run does (``scantalk train CONFIG``, or :func:`train` from Python):

1. Reads the datasets of the config into train / val splits (one :class:`Sequence` per step, as the paper)
   with ``data.num_workers`` DataLoader workers; each DDP rank gets a disjoint shard of every epoch.
2. Computes the surface operators ONCE per neutral mesh through the on-disk operator cache
   (key: the neutral's vertices and faces) and keeps them in memory for the whole run.
3. Trains with Adam (lr 1e-4 by default, ``optim.lr_steps``, ``optim.lr_scale`` per module), the losses of
   :mod:`scantalk.train.losses`, clipping AFTER ``backward``, gradient accumulation, frame chunking.
4. Validates every ``train.val_every`` epochs: loss, and LVE / MVE / FDD through
   ``scantalk.evaluate.metrics.compute_metrics`` when the lip / upper-face masks are known.
5. Writes, on rank 0 only, atomically (temp folder + rename):

   * ``OUT/checkpoints/last/`` every epoch and every ``train.save_every_steps`` steps: ``config.json`` +
     ``model.safetensors`` (``scantalk.nn.checkpoint.load_model`` loads it) + ``trainer_state.safetensors``
     (optimiser tensors, torch RNG states) + ``trainer_state.json`` (epoch, position, step, best metric,
     numpy/python RNG states, history); ``OUT/checkpoints/best/``: the best validated model;
   * ``OUT/log.csv`` (one row per logged number), ``OUT/train_config.json``, ``OUT/summary.json``, TensorBoard.

``--resume`` continues from ``OUT/checkpoints/last`` after a crash or a kill: the model,
optimiser, RNG states and the position inside the epoch are restored, so nothing is lost
beyond the last save, and a resumed run reproduces the uninterrupted one. Resumed on another
validation split, ``best`` is re-chosen on the new one (:func:`scantalk.train.state.reselect_best`).

Frozen-encoder mode (``train.frozen_encoder``): the audio encoder is frozen and its features
are computed once per sequence and cached (:mod:`scantalk.train.features`); only the audio
projection, the temporal module and the mesh encoder / decoder are trained. The saved model
is still the full model (the frozen encoder's weights included) and runs from raw audio.

This module is the loop and validation; the data wrapping is :mod:`scantalk.train.data`, the
checkpoints and resume :mod:`scantalk.train.state`, the log :mod:`scantalk.train.runlog`.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from scantalk.atomic import atomic_write_text
from scantalk.errors import ConfigError, DataError, ScanTalkError
from scantalk.evaluate.metrics import compute_metrics
from scantalk.geometry.cache import get_operators
from scantalk.nn.checkpoint import load_model
from scantalk.nn.diffusion_net import TorchOperators
from scantalk.nn.scantalk import ScanTalk, ScanTalkConfig
from scantalk.train.config import TrainConfig, config_to_dict
from scantalk.train.data import (
    LazyItem,
    SplitData,
    array_sha,
    load_dataset_splits,
    make_loader,
)
from scantalk.train.distributed import (
    DistInfo,
    all_reduce_mean,
    barrier,
    init_distributed,
    shard_indices,
    shutdown_distributed,
    wrap_model,
)
from scantalk.train.features import FeatureCache
from scantalk.train.losses import scantalk_loss
from scantalk.train.masks import DatasetMasks
from scantalk.train.runlog import RunLog
from scantalk.train.state import (
    existing_checkpoint,
    load_last,
    maybe_save_best,
    reselect_best,
    state_dict_sha256,
    val_split_sha256,
    write_checkpoint,
)
from scantalk.train.step import (
    StepModule,
    param_groups,
    seed_everything,
    select_device,
    step_seed,
)
from scantalk.train.widen import check_init_architecture

__all__ = ["SplitData", "StepModule", "TrainResult", "Trainer", "seed_everything", "select_device", "state_dict_sha256", "train"]

log = logging.getLogger(__name__)

TRAINER_STATE_VERSION = 1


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
        self.masks = DatasetMasks(cfg.data.datasets, masks)
        self.step_callback = step_callback
        self.info = DistInfo()
        self.device = torch.device("cpu")
        self._ops: dict[str, Any] = {}
        self.epoch = 0
        self.pos_in_epoch = 0  # sequences of the current epoch already trained (this rank)
        self.step = 0  # optimiser steps
        self.micro_step = 0  # sequences trained (this rank)
        self.best_metric: float | None = None
        self.val_split_sha256: str | None = None  # the validation split's identity (saved; checked on resume)
        self.resumed_val_split_sha256: str | None = None
        self.history: list[dict[str, Any]] = []
        self.skipped: list[str] = []
        self.shard_log: list[list[str]] = []
        self.epoch_sums: dict[str, float] = {}
        self.epoch_count = 0
        self.log = RunLog(self.out_dir / "log.csv", enabled=False)

    # ---------------------------------------------------------------- setup

    @property
    def ckpt_dir(self) -> Path:
        return self.out_dir / "checkpoints"

    def _build_model(self) -> torch.nn.Module:
        if not self.cfg.init_from:
            try:
                return ScanTalk(ScanTalkConfig.from_dict(dict(self.cfg.model)))
            except ScanTalkError as exc:
                raise ConfigError(f"[model]: {exc}") from exc
        model = load_model(self.cfg.init_from)
        check_init_architecture(self.cfg.init_from, dict(self.cfg.model), model.config.to_dict())
        if model.config.rest_latent:  # it describes the starting weights, not the ones trained here
            model.config = model.config.replace(rest_latent=())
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
                out[k].items = list(out[k].items) + [LazyItem(part, i) for i in range(len(part))]
                out[k].datasets += [spec.label] * len(part)
            if self.info.is_main:
                log.info("%s: %d train, %d val sequences (%s)", spec.label, len(splits["train"]), len(splits["val"]), spec.root)
        if not out["train"].items:
            names = ", ".join(f"{d.label} ({d.root})" for d in self.cfg.data.datasets)
            raise DataError(f"the training split is empty for {names}: check the roots and the split protocol")
        return out

    def operators_for(self, sample: dict[str, Any]) -> Any:
        """Torch operators of a sample's neutral mesh, computed once per neutral (cached)."""
        template, faces = sample["template"], sample["faces"]
        key = f"{sample['topology']}:{array_sha(template, faces if faces is not None else np.zeros(0))}"
        ops = self._ops.get(key)
        if ops is None:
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

    def _rows(self, split: str, values: dict[str, float], *, dataset: str = "", sequence: str = "") -> list[dict[str, Any]]:
        return RunLog.rows(split, values, epoch=self.epoch, step=self.step, dataset=dataset, sequence=sequence)

    def save_last(self) -> None:
        """Write the resumable ``last`` checkpoint (rank 0; all ranks synchronise)."""
        if self.info.is_main:
            write_checkpoint(self, "last", with_state=True)
        barrier(self.info)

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
            lip_np, _ = self.masks.for_sample(sample)
            lip = None if lip_np is None else torch.as_tensor(lip_np, dtype=torch.long, device=pred.device)
        T = min(pred.shape[0], target.shape[0])
        template = torch.as_tensor(sample["template"], device=pred.device)
        return scantalk_loss(pred[:T], target[:T], self.cfg.loss, lip, template)

    def _loader(self, split: SplitData, order: Sequence[int], epoch: int) -> torch.utils.data.DataLoader:
        return make_loader(split, order, seed=self.cfg.train.seed * 1000 + epoch, num_workers=self.cfg.data.num_workers)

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
            self.epoch_sums, self.epoch_count = {}, 0
        sums = self.epoch_sums
        last_good: dict[str, Any] | None = None
        bar = None
        if cfg.train.progress and self.info.is_main:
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
            seed_everything(step_seed(cfg.train.seed, self.info.rank, self.micro_step))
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
                self.epoch_count += 1
            self.pos_in_epoch += 1
            self.micro_step += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{parts['loss']:.3g}")
            if boundary:
                pending = 0
                gnorm = self._optimizer_step()
                if weight > 0:
                    self.log.write(self._rows("train", {**parts, "grad_norm": gnorm, "lr": self.optimizer.param_groups[0]["lr"]},
                                              dataset=sample["dataset"], sequence=sample["name"]))
                self._after_step()
        if bar is not None:
            bar.close()
        mean = {k: v / max(self.epoch_count, 1) for k, v in sums.items()}
        mean["sequences"] = float(self.epoch_count)
        return all_reduce_mean(mean, self.info, self.device)

    def _optimizer_step(self) -> float:
        """Clip (AFTER backward), step, zero the gradients; returns the norm before clipping.

        A non-finite gradient norm (identical on every rank, since gradients are averaged)
        skips the update on every rank.
        """
        clip = self.cfg.optim.grad_clip
        gnorm = float(torch.nn.utils.clip_grad_norm_(self.trainable, clip if clip > 0 else float("inf")))
        for group in self.optimizer.param_groups:  # the config's schedule, also after a resume
            group["lr"] = self.cfg.optim.lr_at(self.step) * group.get("lr_scale", 1.0)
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
            masks = [self.masks.for_sample(smp) for smp in d["samples"]]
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
            self.log.close()
            shutdown_distributed(self.info)

    def _fit(self) -> TrainResult:
        cfg = self.cfg
        if cfg.train.deterministic:
            torch.use_deterministic_algorithms(True)
        seed_everything(cfg.train.seed)  # same initial weights on every rank
        self.model = self._build_model().to(self.device)
        feature_cache = None
        if cfg.train.frozen_encoder:
            enc = self._audio_encoder(self.model)
            enc.requires_grad_(False)
            enc_cfg = getattr(enc, "audio_config", None)
            cache_dir = Path(cfg.train.feature_cache) if cfg.train.feature_cache else self.out_dir / "features"
            feature_cache = FeatureCache(cache_dir, enc, enc_cfg, self.device)
        self.trainable = [p for p in self.model.parameters() if p.requires_grad]
        if not self.trainable:
            raise ConfigError("the model has no trainable parameter")
        self.optimizer = torch.optim.Adam(
            param_groups(self.model, cfg.optim.lr_scale), lr=cfg.optim.lr, betas=tuple(cfg.optim.betas),
            weight_decay=cfg.optim.weight_decay
        )
        resumed = False
        if self.resume:
            resumed = load_last(self)
            if not resumed and self.info.is_main:
                log.warning("--resume: no checkpoint in %s; starting from scratch", self.ckpt_dir)
        elif existing_checkpoint(self.ckpt_dir / "last") is not None:
            raise ConfigError(
                f"{self.out_dir} already holds a training run: continue it with --resume, or choose another --out"
            )
        step_module = StepModule(self.model, cfg.optim.frame_chunk)
        self.train_module = wrap_model(step_module, self.info, self.device, find_unused_parameters=cfg.train.find_unused_parameters)
        if self.info.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            if self.ckpt_dir.is_dir():  # leftovers of a save interrupted by a kill
                for stale in self.ckpt_dir.glob(".*.tmp"):
                    shutil.rmtree(stale, ignore_errors=True)
            atomic_write_text(self.out_dir / "train_config.json", json.dumps(config_to_dict(cfg), indent=1), fsync=True)
        self.log.enabled = self.info.is_main
        self.masks.verbose = self.info.is_main
        self.log.start(resumed=resumed, epoch=self.epoch, step=self.step,
                       tensorboard_dir=self.out_dir / "tensorboard" if cfg.train.tensorboard else None)
        splits = self._load_splits()
        splits.setdefault("val", SplitData([], []))
        self.val_split_sha256 = val_split_sha256(splits["val"])
        if resumed and self.resumed_val_split_sha256 != self.val_split_sha256 and cfg.train.val_every and splits["val"].items:
            reselect_best(self, splits["val"], feature_cache)  # the record was set on another split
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
                self.log.write(self._rows("train_epoch", {k: v for k, v in record.items() if k not in ("epoch", "step")}))
                if cfg.train.val_every and self.epoch % cfg.train.val_every == 0 and splits["val"].items:
                    val = self.validate(splits["val"], feature_cache)
                    record.update(val)
                    if self.info.is_main and val:
                        self.log.write(self._rows("val", val))
                        maybe_save_best(self, val)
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
        atomic_write_text(
            rank_dir / f"rank{self.info.rank}.json",
            json.dumps({"rank": self.info.rank, "world_size": self.info.world_size, "step": self.step,
                        "state_dict_sha256": state_dict_sha256(self.model), "sequences_per_epoch": self.shard_log}, indent=1),
            fsync=True,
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
            atomic_write_text(self.out_dir / "summary.json", json.dumps(summary, indent=1, default=float), fsync=True)
        return result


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
