"""A tiny speech-driven dataset in the scantalk generic layout, generated for the trainer tests.

Each sequence: a 0.4-0.7 s "voiced" audio clip (a tone whose loudness envelope varies), a
162-vertex sphere neutral (radius 0.1 m, one per subject, slightly different shapes) and
ground truth where the lower "jaw" vertices move down with the audio envelope. A model that
hears the audio can fit it; the lip mask is the moving region.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import soundfile as sf

from scantalk.geometry.io import write_mesh
from scantalk.geometry.mesh import Mesh
from tests.helpers import icosphere

SR = 16000
FPS = 25


def _envelope(rng: np.random.Generator, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """(N,) audio at 16 kHz and (T,) per-frame envelope in [0, 1]."""
    n = int(seconds * SR)
    t = np.arange(n) / SR
    knots = rng.uniform(0.0, 1.0, size=int(seconds * 8) + 2)
    env = np.interp(t, np.linspace(0, seconds, len(knots)), knots)
    f0 = rng.uniform(120, 220)
    audio = 0.5 * env * np.sin(2 * np.pi * f0 * t) + 0.2 * env * np.sin(2 * np.pi * 3 * f0 * t)
    audio += 0.003 * rng.standard_normal(n)
    frames = int(seconds * FPS)
    frame_env = np.interp((np.arange(frames) + 0.5) / FPS, t, env)
    return audio.astype(np.float32), frame_env


def make_generic_dataset(
    root: Path,
    *,
    subjects: tuple[str, ...] = ("A", "B"),
    train_per_subject: int = 3,
    val_per_subject: int = 1,
    test_per_subject: int = 1,
    seed: int = 0,
    subdivisions: int = 2,
) -> dict[str, object]:
    """Write the dataset under ``root``; returns the names per split and the mask files."""
    rng = np.random.default_rng(seed)
    (root / "meshes").mkdir(parents=True, exist_ok=True)
    base_v, faces = icosphere(subdivisions, 0.1)
    lip = np.nonzero(base_v[:, 1] < -0.06)[0].astype(np.int64)
    upper = np.nonzero(base_v[:, 1] > 0.05)[0].astype(np.int64)
    np.save(root / "lip_mask.npy", lip)
    np.save(root / "upper_mask.npy", upper)
    weight = np.clip((-base_v[:, 1] - 0.03) / 0.07, 0.0, 1.0)  # (V,) jaw weight
    splits: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    for s_i, subject in enumerate(subjects):
        scale = np.array([1.0 + 0.05 * s_i, 1.0 - 0.03 * s_i, 1.0])
        neutral = base_v * scale
        mesh_rel = f"meshes/{subject}.ply"
        write_mesh(root / mesh_rel, Mesh(neutral, faces))
        counts = {"train": train_per_subject, "val": val_per_subject, "test": test_per_subject}
        k = 0
        for split, count in counts.items():
            for _ in range(count):
                name = f"{subject}_s{k:02d}"
                k += 1
                seconds = float(rng.uniform(0.4, 0.7))
                audio, env = _envelope(rng, seconds)
                disp = np.zeros((len(env), len(neutral), 3))
                disp[:, :, 1] = -0.01 * env[:, None] * weight[None, :]
                verts = (neutral[None] + disp).astype(np.float32)
                d = root / "sequences" / name
                d.mkdir(parents=True, exist_ok=True)
                np.save(d / "vertices.npy", verts)
                sf.write(d / "audio.wav", audio, SR)
                meta = {"subject": subject, "neutral": mesh_rel, "fps": FPS, "audio": "audio.wav",
                        "vertices": "vertices.npy", "topology": "sphere162"}
                (d / "meta.json").write_text(json.dumps(meta))
                splits[split].append(name)
    desc = {"format": "scantalk-generic", "version": 1, "name": "tiny", "splits": splits}
    (root / "dataset.json").write_text(json.dumps(desc))
    return {"splits": splits, "lip_mask": root / "lip_mask.npy", "upper_mask": root / "upper_mask.npy"}


def tiny_model_config() -> dict[str, object]:
    """A tiny random-init ScanTalk (mel encoder, width 8): trains in well under a second per epoch."""
    return {"latent": 8, "width": 8, "n_block": 2, "mlp_hidden": [8, 8], "k_eig": 16, "temporal_layers": 1,
            "audio": {"kind": "mel", "mel_dim": 16}}


def tiny_train_config(root: Path, info: dict[str, object], **train: object) -> dict[str, object]:
    """A config dict for the tiny dataset at ``root`` (``train`` entries override ``[train]``)."""
    return {
        "model": tiny_model_config(),
        "data": {"datasets": [{"kind": "generic", "root": str(root), "lip_mask": str(info["lip_mask"]),
                               "upper_mask": str(info["upper_mask"])}]},
        "optim": {"lr": 3e-3},
        "loss": {"mse": 1.0, "lip": 1.0, "velocity": 1.0},
        "train": {"epochs": 2, "progress": False, "seed": 3, **train},
    }
