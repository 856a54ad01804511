"""Generators of small datasets in each EXACT published layout (written into a tmp folder by the tests).

Templates are the real ones from ../shared/data/meshes/ when present (copied into the tmp folder only,
never into the repository), otherwise generated meshes with the right vertex counts.
"""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import soundfile as sf

from scantalk.constants import SAMPLE_RATE
from scantalk.geometry.io import read_mesh, write_mesh
from scantalk.geometry.mesh import Mesh
from tests.support.audio import noisy_tone
from tests.support.meshes import icosphere, strip_mesh, write_obj, write_ply
from tests.support.shared import SHARED

VOCASET_SUBJECTS = [
    "FaceTalk_170728_03272_TA", "FaceTalk_170904_00128_TA", "FaceTalk_170725_00137_TA",
    "FaceTalk_170915_00223_TA", "FaceTalk_170811_03274_TA", "FaceTalk_170913_03279_TA",
    "FaceTalk_170904_03276_TA", "FaceTalk_170912_03278_TA", "FaceTalk_170811_03275_TA",
    "FaceTalk_170908_03277_TA", "FaceTalk_170809_00138_TA", "FaceTalk_170731_00024_TA",
]
BIWI_SUBJECTS = ["F1", "F2", "F3", "F4", "F5", "F6", "F7", "F8", "M1", "M2", "M3", "M4", "M5", "M6"]
MULTIFACE_SUBJECTS = [
    "20171024", "20180226", "20180227", "20180406", "20180418", "20180426", "20180510", "20180927",
    "20190529", "20190828", "20190521", "20181017", "20180105",
]


def _real_or_generated(shared_rel: str, dest: Path, num_vertices: int, seed: int) -> None:
    src = SHARED / shared_rel
    if src.is_file():
        shutil.copyfile(src, dest)
        return
    v, f = strip_mesh(num_vertices, seed)
    (write_obj if dest.suffix == ".obj" else write_ply)(dest, v, f)


def flame_mesh(dest_dir: Path) -> Path:
    """FLAME_sample.ply (real when ../shared is there, else a generated 5023-vertex mesh)."""
    path = dest_dir / "FLAME_sample.ply"
    _real_or_generated("data/meshes/flame/FLAME_sample.ply", path, 5023, 1)
    return path


def vocaset_template(subject: str, k: int) -> np.ndarray:
    src = SHARED / "data/meshes/vocaset_templates" / f"{subject}.ply"
    if src.is_file():
        return read_mesh(src).vertices
    return strip_mesh(5023, 100 + k)[0]


def _motion(template: np.ndarray, frames: int, fps: float, seed: int) -> np.ndarray:
    """(T, V, 3) float32: template + a smooth 1 mm motion, frame t at time t / fps."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[:, None, None] / fps
    amp = rng.normal(0, 1e-3, (1, template.shape[0], 3))
    return (template[None] + amp * np.sin(2 * np.pi * 2.0 * t + 0.3)).astype(np.float32)


def make_vocaset_faceformer(
    root: Path, subjects: list[str], sentences: list[int], frames60: int = 12
) -> dict:
    """``vertices_npy/<subj>_sentenceNN.npy`` (T, 15069) @60 fps, ``wav/`` (22 kHz), ``templates.pkl``."""
    (root / "vertices_npy").mkdir(parents=True)
    (root / "wav").mkdir()
    templates = {}
    for k, subj in enumerate(subjects):
        templates[subj] = vocaset_template(subj, k)
        for s in sentences:
            name = f"{subj}_sentence{s:02d}"
            verts = _motion(templates[subj], frames60, 60.0, 10 * k + s)
            np.save(root / "vertices_npy" / f"{name}.npy", verts.reshape(frames60, -1).astype(np.float64))
            sf.write(root / "wav" / f"{name}.wav", noisy_tone(frames60 / 60.0, 22050, s), 22050)
    with open(root / "templates.pkl", "wb") as fh:
        pickle.dump(templates, fh, protocol=2)
    flame_mesh(root)
    return templates


def make_vocaset_official(root: Path, subjects: list[str], sentences: list[int], frames60: int = 12) -> dict:
    """``data_verts.npy`` (N, 5023, 3), ``raw_audio_fixed.pkl``, ``templates.pkl``, ``subj_seq_to_idx.pkl``."""
    root.mkdir(parents=True, exist_ok=True)
    templates, index, audio, chunks = {}, {}, {}, []
    row = 0
    for k, subj in enumerate(subjects):
        templates[subj] = vocaset_template(subj, k)
        index[subj], audio[subj] = {}, {}
        for s in sentences:
            sent = f"sentence{s:02d}"
            verts = _motion(templates[subj], frames60, 60.0, 10 * k + s)
            chunks.append(verts)
            # frame numbers as in VOCAset: 1-based keys, stored in shuffled dict order
            frames = {f + 1: row + f for f in range(frames60)}
            index[subj][sent] = dict(reversed(list(frames.items())))
            row += frames60
            pcm = (noisy_tone(frames60 / 60.0, 22000, s) * 32767).astype(np.int16)
            audio[subj][sent] = {"audio": pcm, "sample_rate": 22000}
    np.save(root / "data_verts.npy", np.concatenate(chunks).astype(np.float32))
    for name, obj in (("templates.pkl", templates), ("subj_seq_to_idx.pkl", index), ("raw_audio_fixed.pkl", audio)):
        with open(root / name, "wb") as fh:
            pickle.dump(obj, fh, protocol=2)
    flame_mesh(root)
    return templates


def make_biwi6(root: Path, subjects: list[str], sequences: list[str], frames: int = 10) -> None:
    """``vertices/<subj>_<seq>.npy`` (T, 11685), ``wav/`` (44.1 kHz stereo), ``templates/<subj>.obj``; 25 fps.

    Sequences like ``e01`` make emotional takes (``F1_e01.wav``, 4th character ``e``).
    """
    for d in ("vertices", "wav", "templates"):
        (root / d).mkdir(parents=True)
    for k, subj in enumerate(subjects):
        tpath = root / "templates" / f"{subj}.obj"
        _real_or_generated(f"data/meshes/biwi6_templates/{subj}.obj", tpath, 3895, 200 + k)
        tmpl = read_mesh(tpath).vertices
        for j, seq in enumerate(sequences):
            name = f"{subj}_{seq}"
            np.save(root / "vertices" / f"{name}.npy", _motion(tmpl, frames, 25.0, k * 31 + j).reshape(frames, -1))
            sf.write(root / "wav" / f"{name}.wav", noisy_tone(frames / 25.0, 44100, j, channels=2), 44100)


def make_multiface(root: Path, subjects: list[str], sequences: list[str], frames: int = 9) -> None:
    """``vertices/<date>_<seq>.npy`` (T, 16413), ``wav/`` (48 kHz), ``templates/<date>.ply``; 30 fps."""
    for d in ("vertices", "wav", "templates"):
        (root / d).mkdir(parents=True)
    for k, subj in enumerate(subjects):
        tpath = root / "templates" / f"{subj}.ply"
        _real_or_generated(f"data/meshes/multiface_templates/{subj}.ply", tpath, 5471, 300 + k)
        tmpl = read_mesh(tpath).vertices
        for j, seq in enumerate(sequences):
            name = f"{subj}_{seq}"
            np.save(root / "vertices" / f"{name}.npy", _motion(tmpl, frames, 30.0, k * 17 + j).reshape(frames, -1))
            sf.write(root / "wav" / f"{name}.wav", noisy_tone(frames / 30.0, 48000, j), 48000)


def make_generic(
    root: Path,
    sequences: dict[str, dict],
    meshes: dict[str, int],
    splits: dict[str, list[str]] | None = None,
    name: str = "toy",
    mesh_data: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
) -> None:
    """The scantalk generic layout (docs/interfaces.md).

    Args:
        sequences: seq name -> {"subject", "mesh" (key of ``meshes``), "fps", "frames"} (+ free extra keys).
        meshes: mesh key -> vertex count (generated meshes, written as PLY).
        mesh_data: mesh key -> (vertices, faces) to use instead of a generated mesh.
    """
    (root / "meshes").mkdir(parents=True)
    verts_of = {}
    for k, (key, nv) in enumerate(meshes.items()):
        v, f = (mesh_data or {}).get(key) or strip_mesh(nv, 400 + k)
        write_ply(root / "meshes" / f"{key}.ply", v, f)
        verts_of[key] = v
    desc = {"format": "scantalk-generic", "version": 1, "name": name}
    if splits is not None:
        desc["splits"] = splits
    (root / "dataset.json").write_text(json.dumps(desc))
    for j, (seq, spec) in enumerate(sequences.items()):
        d = root / "sequences" / seq
        d.mkdir(parents=True)
        fps, frames = float(spec["fps"]), int(spec["frames"])
        meta = {k: v for k, v in spec.items() if k not in ("mesh", "frames")}
        meta.update({"neutral": f"meshes/{spec['mesh']}.ply", "fps": fps, "audio": "audio.wav",
                     "vertices": "vertices.npy", "topology": spec["mesh"]})
        (d / "meta.json").write_text(json.dumps(meta))
        np.save(d / "vertices.npy", _motion(verts_of[spec["mesh"]], frames, fps, j))
        sf.write(d / "audio.wav", noisy_tone(frames / fps, 16000, j), 16000)


GENERIC_FPS = 25


def _envelope(rng: np.random.Generator, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """(N,) audio at 16 kHz and (T,) per-frame envelope in [0, 1]."""
    n = int(seconds * SAMPLE_RATE)
    t = np.arange(n) / SAMPLE_RATE
    knots = rng.uniform(0.0, 1.0, size=int(seconds * 8) + 2)
    env = np.interp(t, np.linspace(0, seconds, len(knots)), knots)
    f0 = rng.uniform(120, 220)
    audio = 0.5 * env * np.sin(2 * np.pi * f0 * t) + 0.2 * env * np.sin(2 * np.pi * 3 * f0 * t)
    audio += 0.003 * rng.standard_normal(n)
    frames = int(seconds * GENERIC_FPS)
    frame_env = np.interp((np.arange(frames) + 0.5) / GENERIC_FPS, t, env)
    return audio.astype(np.float32), frame_env


def small_procedural_synth(root: Path) -> Path:
    """``scantalk synth`` at ``root``: 8 espeak-ng sequences on 4 procedural heads (1.2-1.6k vertices),
    seen topologies only (needs espeak-ng)."""
    from scantalk.data.synthetic.generate import SynthConfig, write_dataset

    write_dataset(SynthConfig(out=root, sequences=8, seed=0, identities=("procedural",), procedural_count=4,
                              procedural_resolution=(1200, 1600), unseen_topologies=False, progress=False))
    return root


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
                sf.write(d / "audio.wav", audio, SAMPLE_RATE)
                meta = {"subject": subject, "neutral": mesh_rel, "fps": GENERIC_FPS, "audio": "audio.wav",
                        "vertices": "vertices.npy", "topology": "sphere162"}
                (d / "meta.json").write_text(json.dumps(meta))
                splits[split].append(name)
    desc = {"format": "scantalk-generic", "version": 1, "name": "tiny", "splits": splits}
    (root / "dataset.json").write_text(json.dumps(desc))
    return {"splits": splits, "lip_mask": root / "lip_mask.npy", "upper_mask": root / "upper_mask.npy"}
