"""Generators of small datasets in each EXACT published layout (written into a tmp folder by the tests).

Templates are the real ones from ../shared/data/meshes/ when present (copied into the tmp folder only,
never into the repository), otherwise generated meshes with the right vertex counts.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import soundfile as sf

from scantalk.geometry.io import read_mesh
from tests.helpers import grid_mesh

REPO_ROOT = Path(__file__).resolve().parents[2]
SHARED = Path(os.environ.get("SCANTALK_SHARED", REPO_ROOT.parent / "shared"))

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


def strip_mesh(num_vertices: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A connected triangle mesh with exactly ``num_vertices`` vertices (rows of 50 + a partial row), metres."""
    cols = 50
    idx = np.arange(num_vertices)
    r, c = idx // cols, idx % cols
    rng = np.random.default_rng(seed)
    v = np.stack([c * 0.004 - 0.1, r * 0.004 - 0.1, 0.01 * np.sin(c / 7.0)], 1) + rng.normal(0, 1e-4, (num_vertices, 3))
    faces = []
    rows = (num_vertices + cols - 1) // cols
    for row in range(rows - 1):
        for col in range(cols - 1):
            a, b = row * cols + col, row * cols + col + 1
            d, e = a + cols, b + cols
            if e < num_vertices:
                faces += [[a, b, e], [a, e, d]]
            elif d < num_vertices:
                faces += [[a, b, d]]
    return v, np.asarray(faces, dtype=np.int64)


def write_obj(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")


def write_ply(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    head = (
        f"ply\nformat ascii 1.0\nelement vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    body = [f"{x:.9g} {y:.9g} {z:.9g}" for x, y, z in v] + [f"3 {a} {b} {c}" for a, b, c in f]
    path.write_text(head + "\n".join(body) + "\n")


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


def _speech(seconds: float, rate: int, seed: int, channels: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = int(round(seconds * rate))
    x = 0.3 * np.sin(2 * np.pi * 220 * np.arange(n) / rate) + 0.01 * rng.standard_normal(n)
    x = x.astype(np.float32)
    return np.stack([x] * channels, 1) if channels > 1 else x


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
            sf.write(root / "wav" / f"{name}.wav", _speech(frames60 / 60.0, 22050, s), 22050)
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
            pcm = (_speech(frames60 / 60.0, 22000, s) * 32767).astype(np.int16)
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
            sf.write(root / "wav" / f"{name}.wav", _speech(frames / 25.0, 44100, j, channels=2), 44100)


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
            sf.write(root / "wav" / f"{name}.wav", _speech(frames / 30.0, 48000, j), 48000)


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
        sf.write(d / "audio.wav", _speech(frames / fps, 16000, j), 16000)


def synthetic_face(with_mouth: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A VOCA-frame face-like height field (nose bump, lip bumps) with an optional mouth slit; lips indices."""
    n = 61
    xs = np.linspace(-0.08, 0.08, n)
    ys = np.linspace(-0.1, 0.08, n)
    gx, gy = np.meshgrid(xs, ys)
    z = 0.03 * np.exp(-(gx**2 + (gy + 0.0) ** 2) / (2 * 0.012**2))  # nose at y = 0
    z += 0.012 * np.exp(-(gx**2 / (2 * 0.02**2) + (gy + 0.035) ** 2 / (2 * 0.005**2)))  # upper lip
    z += 0.012 * np.exp(-(gx**2 / (2 * 0.02**2) + (gy + 0.055) ** 2 / (2 * 0.005**2)))  # lower lip
    z += 0.02 * np.exp(-(gx**2 / (2 * 0.01**2) + (gy + 0.09) ** 2 / (2 * 0.008**2))) * 0.3  # chin
    v = np.stack([gx.ravel(), gy.ravel(), z.ravel()], 1)
    _, f = grid_mesh(n)
    if with_mouth:
        slit = (np.abs(v[:, 0]) < 0.022) & (np.abs(v[:, 1] + 0.045) < 0.002)
        f = f[~np.any(slit[f], axis=1)]
    truth = np.flatnonzero((np.abs(v[:, 0]) < 0.03) & (v[:, 1] > -0.065) & (v[:, 1] < -0.025))
    return v, f, truth
