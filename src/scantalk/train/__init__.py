"""Training: losses and the trainer (single process or torchrun DDP).

* :mod:`scantalk.train.config` -- ``TrainConfig`` (TOML / JSON config files, every key documented)
* :mod:`scantalk.train.losses` -- MSE (paper Eq. 7), lip-masked MSE, velocity along time
* :mod:`scantalk.train.trainer` -- ``train(cfg, out_dir, resume=...)`` / ``Trainer`` (the loop, validation)
* :mod:`scantalk.train.data` -- datasets -> splits of lazily loaded, checked samples; the DataLoader
* :mod:`scantalk.train.step` -- ``StepModule`` (one training forward, what DDP wraps), devices, seeds
* :mod:`scantalk.train.state` -- checkpoints ``last`` / ``best``, the resumable state and resume
* :mod:`scantalk.train.runlog` -- ``log.csv`` and TensorBoard
* :mod:`scantalk.train.masks` -- lip / upper-face ids per dataset (files or derived)
* :mod:`scantalk.train.distributed` -- DDP helpers (torchrun env, sharding, rank-0 I/O)
* :mod:`scantalk.train.features` -- frozen-encoder feature cache

Example::

    from scantalk.train import load_config, train
    result = train(load_config("configs/vocaset.toml"), "runs/vocaset")
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["TrainConfig", "load_config", "train", "Trainer", "TrainResult", "LossWeights"]

_LAZY = {
    "TrainConfig": "scantalk.train.config",
    "load_config": "scantalk.train.config",
    "LossWeights": "scantalk.train.losses",
    "train": "scantalk.train.trainer",
    "Trainer": "scantalk.train.trainer",
    "TrainResult": "scantalk.train.trainer",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'scantalk.train' has no attribute {name!r}")
