"""Training data of the default model: decimated training faces with augmented speech.

``build_lowres(src, dst)`` reads a ``scantalk synth`` dataset and writes a generic dataset whose
TRAINING split holds, for every training sequence, ``copies`` versions on decimated copies of its
face (1.5-2.5k vertices; the ground truth is transferred exactly through the barycentric
correspondence of :func:`scantalk.data.synthetic.transfer.decimate`) with augmented audio (gain,
noise, 8 kHz band-limit, reverberation, chosen per copy), and whose VALIDATION split is a subset
of the source's validation sequences at FULL resolution, unaugmented (model selection sees the
resolution the model is used at). The test splits are not copied: the reproduction script scores
them on the source dataset.

The decoder's cost is linear in the vertex count, so a step on a 2k-vertex face costs about
2.5x less than on FLAME's 5k; DiffusionNet is discretisation-agnostic, which is what lets a
model trained on coarse faces run on fine ones.
"""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np

from scantalk.atomic import atomic_save_npy, atomic_write_text
from scantalk.data.synthetic.transfer import decimate
from scantalk.geometry.io import read_mesh, write_mesh
from scantalk.geometry.mesh import Mesh

TARGET_VERTICES = (1500, 2500)
SAMPLE_RATE = 16000


def decimate_to(mesh: Mesh, target: int = 2000, seed: int = 0, jitter: float = 0.3):
    """Decimate ``mesh`` to about ``target`` vertices (cell size by bisection); (mesh, correspondence)."""
    if mesh.num_vertices <= TARGET_VERTICES[1]:
        return decimate(mesh, cell=0.003, jitter=jitter, seed=seed)
    lo, hi = 0.002, 0.015
    best = None
    for _ in range(8):
        cell = 0.5 * (lo + hi)
        d, c = decimate(mesh, cell=cell, jitter=jitter, seed=seed)
        if best is None or abs(d.num_vertices - target) < abs(best[0].num_vertices - target):
            best = (d, c)
        if TARGET_VERTICES[0] <= d.num_vertices <= TARGET_VERTICES[1] and abs(d.num_vertices - target) < 250:
            break
        if d.num_vertices > target:
            lo = cell
        else:
            hi = cell
    return best


def augment_audio(audio: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """A randomly degraded copy of a 16 kHz waveform, and what was done (JSON)."""
    import soxr

    a = audio.astype(np.float64)
    info: dict = {}
    if rng.random() < 0.35:  # telephone band: down to 8 kHz and back
        a = soxr.resample(soxr.resample(a, SAMPLE_RATE, 8000), 8000, SAMPLE_RATE)[: len(audio)]
        a = np.pad(a, (0, len(audio) - len(a)))
        info["band_limit_hz"] = 4000
    if rng.random() < 0.35:  # a small room: exponentially decaying noise impulse response
        rt60 = float(rng.uniform(0.15, 0.5))
        n = int(rt60 * SAMPLE_RATE)
        ir = rng.standard_normal(n) * np.exp(-6.9 * np.arange(n) / n)
        ir[0] = 1.0
        ir /= np.sqrt((ir**2).sum())
        a = np.convolve(a, ir)[: len(audio)]
        info["reverb_rt60_s"] = rt60
    if rng.random() < 0.6:
        snr = float(rng.uniform(15, 40))
        p = float(np.mean(a**2)) + 1e-12
        a = a + rng.standard_normal(len(a)) * np.sqrt(p / 10 ** (snr / 10))
        info["noise_snr_db"] = snr
    gain = float(10 ** (rng.uniform(-12, 6) / 20))
    a = a * gain
    info["gain"] = gain
    peak = float(np.abs(a).max())
    if peak > 0.99:
        a *= 0.99 / peak
    return a.astype(np.float32), info


def _write_wav(path: Path, audio: np.ndarray) -> None:
    import soundfile

    soundfile.write(str(path), audio, SAMPLE_RATE, subtype="PCM_16", format="WAV")


def build_lowres(src: Path, dst: Path, *, copies: int = 2, val_sequences: int = 16, seed: int = 0,
                 per_epoch: int = 1, max_train: int = 0, train_list: list[str] | None = None) -> dict:
    """Write the decimated, augmented training dataset (see the module docstring); returns its summary.

    ``copies`` versions of each training sequence are written (copy 0 keeps the clean audio when
    ``copies > 1``); the training split lists ``per_epoch`` of them per source sequence, taken in
    turn (sequence i gets copies i, i+1, ... mod ``copies``), so that an epoch sees every sentence
    once at the same cost while half the sentences come with degraded audio. ``max_train > 0`` keeps
    that many source sequences, evenly spaced (the frozen Whisper features of a new sequence cost a
    full 30 s encoder pass, several seconds on a busy CPU: fewer sentences, more epochs). ``train_list``
    (names ``<source>-d<copy>``) fixes the training split instead, as the shipped model's was."""
    import soundfile

    desc = json.loads((src / "dataset.json").read_text())
    (dst / "meshes").mkdir(parents=True, exist_ok=True)
    (dst / "sequences").mkdir(parents=True, exist_ok=True)
    decimated: dict[tuple[str, int], tuple[str, object]] = {}
    train_names: list[str] = []
    sources = list(desc["splits"]["train"])
    if train_list is not None:
        chosen: dict[str, set[int]] = {}
        for n in train_list:
            chosen.setdefault(n.rsplit("-d", 1)[0], set()).add(int(n.rsplit("-d", 1)[1]))
        sources = [n for n in sources if n in chosen]
    elif max_train and len(sources) > max_train:
        sources = [sources[i] for i in np.round(np.linspace(0, len(sources) - 1, max_train)).astype(int)]
    for index, name in enumerate(sources):
        meta = json.loads((src / "sequences" / name / "meta.json").read_text())
        key = Path(meta["neutral"]).stem
        verts = None
        audio = None
        for c in range(copies):
            out_name = f"{name}-d{c}"
            out = dst / "sequences" / out_name
            if (c in chosen[name]) if train_list is not None else ((c - index) % copies < per_epoch):
                train_names.append(out_name)
            if (out / "meta.json").exists():
                continue
            if (key, c) not in decimated:
                mesh = read_mesh(src / meta["neutral"])
                d, corr = decimate_to(mesh, seed=zlib.crc32(f"{key}/{c}".encode()) ^ seed)
                dkey = f"{key}-d{c}"
                write_mesh(dst / "meshes" / f"{dkey}.ply", d)
                # the template as the dataset reader will see it (the file's precision)
                decimated[(key, c)] = (dkey, (mesh, corr, read_mesh(dst / "meshes" / f"{dkey}.ply").vertices))
            dkey, (mesh, corr, dtemplate) = decimated[(key, c)]
            if verts is None:
                verts = np.load(src / "sequences" / name / "vertices.npy")
                audio, sr = soundfile.read(str(src / "sequences" / name / "audio.wav"), dtype="float32")
                assert sr == SAMPLE_RATE
            disp = verts.astype(np.float64) - mesh.vertices[None]
            dverts = dtemplate[None] + corr.transfer(disp)
            rng = np.random.default_rng([seed, zlib.crc32(out_name.encode())])
            a, aug = (audio, {}) if c == 0 and copies > 1 else augment_audio(audio, rng)
            out.mkdir(parents=True, exist_ok=True)
            _write_wav(out / "audio.wav", a)
            atomic_save_npy(out / "vertices.npy", dverts.astype(np.float32))
            m = {k: v for k, v in meta.items() if k not in ("articulation",)}
            m.update({"neutral": f"meshes/{dkey}.ply", "topology": dkey, "audio": "audio.wav",
                      "vertices": "vertices.npy", "augmentation": aug, "decimated_from": meta["neutral"]})
            atomic_write_text(out / "meta.json", json.dumps(m, indent=1))
    val_all = list(desc["splits"].get("val", []))
    step = max(1, len(val_all) // max(val_sequences, 1))
    val_names = []
    for name in val_all[::step][:val_sequences]:
        meta = json.loads((src / "sequences" / name / "meta.json").read_text())
        out = dst / "sequences" / name
        out.mkdir(parents=True, exist_ok=True)
        m = {k: v for k, v in meta.items() if k not in ("articulation",)}
        m.update({"neutral": str((src / meta["neutral"]).resolve()),
                  "audio": str((src / "sequences" / name / "audio.wav").resolve()),
                  "vertices": str((src / "sequences" / name / "vertices.npy").resolve())})
        atomic_write_text(out / "meta.json", json.dumps(m, indent=1))
        val_names.append(name)
    summary = {"format": "scantalk-generic", "version": 1, "name": "scantalk-synth-lowres",
               "splits": {"train": train_names, "val": val_names, "test": []},
               "source": str(src), "copies": copies,
               # every decimated mesh, also those an earlier (resumed) run wrote
               "vertices": {m.stem: read_mesh(m).num_vertices for m in sorted((dst / "meshes").glob("*.ply"))}}
    atomic_write_text(dst / "dataset.json", json.dumps(summary, indent=1))
    return summary


# ------------------------------------------------------------------------------------------ sealed faces


def sealed_cut_face(mesh: Mesh) -> tuple[Mesh, np.ndarray] | None:
    """A slit face as ``scantalk animate`` sees a slit-free one: the slit zipped shut
    (:func:`scantalk.data.synthetic.transfer.seal_mouth`, same vertices) and cut open again along
    its lip contact line (:func:`scantalk.geometry.face.cut.cut_mouth_open`).

    Returns (the cut mesh, whose vertices are the face's then K copies of the contact path's
    vertices; ``sources``: (V + K,) the face vertex whose displacement each cut-mesh vertex takes),
    or None when no cut is found. The cut moves the faces below the path to the copies, so a copy
    belongs to the lower lip and the vertex it copies to the upper lip: a path vertex of the slit's
    upper arc keeps its own motion and its copy takes that of the nearest lower-arc vertex; a
    lower-arc one gives its copy its own motion and takes the nearest upper-arc vertex's; a path
    vertex off the slit (skin beyond the corners) moves the same on both sides."""
    from scipy.spatial import cKDTree

    from scantalk.data.synthetic.transfer import seal_mouth, slit_arcs
    from scantalk.geometry.face.cut import cut_mouth_open
    from scantalk.geometry.face.features import mouth_opening_loop

    v, f = mesh.vertices, np.asarray(mesh.faces, dtype=np.int64)
    loop = mouth_opening_loop(v, f)
    if loop is None or len(loop) < 4:
        return None
    sealed = seal_mouth(mesh, loop)
    cut = cut_mouth_open(sealed.vertices, sealed.faces)
    if cut is None:
        return None
    upper, lower = slit_arcs(v, loop)  # the arcs seal_mouth stitched
    if v[upper, 1].mean() < v[lower, 1].mean():
        upper, lower = lower, upper
    upper_tree, lower_tree = cKDTree(v[upper]), cKDTree(v[lower])
    sources = np.concatenate([np.arange(mesh.num_vertices), cut.source])
    in_upper, in_lower = np.isin(cut.source, upper), np.isin(cut.source, lower)
    copies = mesh.num_vertices + np.arange(len(cut.source))
    sources[copies[in_upper]] = lower[lower_tree.query(v[cut.source[in_upper]])[1]]
    sources[cut.source[in_lower]] = upper[upper_tree.query(v[cut.source[in_lower]])[1]]
    return Mesh(cut.vertices, cut.faces), sources


def build_sealed(src: Path, dst: Path, source: Path | None = None, *, val: bool = False) -> dict:
    """Write ``dst``: the training split (and with ``val`` the validation split) of the lowres
    dataset ``src`` on their faces sealed and cut open again (:func:`sealed_cut_face`), the ground
    truth mapped through its ``sources``. Where no cut is found on a decimated training face (a full
    head's mouth is only a few vertices across at 2k vertices), the full-resolution face of
    ``source`` (the ``scantalk synth`` dataset it was decimated from; default: the one ``src``
    names) and its ground truth are used instead; faces cut at neither resolution are left out. The
    validation faces are already full resolution: model selection then also sees slit-free faces
    as ``scantalk animate`` makes them (tried for the default model, not in its recipe: on its two
    validation identities it chose later epochs that scored worse on the test split,
    ``docs/experiments/sealed_validation_quality.json``). The audio files are ``src``'s (no copy)."""
    desc = json.loads((src / "dataset.json").read_text())
    if source is None and desc.get("source"):
        source = Path(desc["source"])
    (dst / "meshes").mkdir(parents=True, exist_ok=True)
    (dst / "sequences").mkdir(parents=True, exist_ok=True)
    # face path -> (mesh key, cut mesh, sources, the face cut, True when it is the full-resolution one)
    faces: dict[str, tuple[str, Mesh, np.ndarray, Mesh, bool] | None] = {}
    splits: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    used: dict[str, set[str]] = {"train": set(), "val": set()}  # the sealed meshes each split uses
    skipped: set[str] = set()
    for split in ("train", "val") if val else ("train",):
        for name in desc["splits"].get(split, []):
            seq = src / "sequences" / name
            meta = json.loads((seq / "meta.json").read_text())
            key = Path(meta["neutral"]).stem
            if key not in faces:
                face, full = read_mesh(src / meta["neutral"]), False
                found = sealed_cut_face(face)
                if found is None and source is not None and meta.get("decimated_from"):
                    face, full = read_mesh(source / meta["decimated_from"]), True
                    found = sealed_cut_face(face)
                mesh_key = f"{Path(meta['decimated_from']).stem if full else key}-sealed"
                faces[key] = None if found is None else (mesh_key, *found, face, full)
                if found is not None and not (dst / "meshes" / f"{mesh_key}.ply").exists():
                    write_mesh(dst / "meshes" / f"{mesh_key}.ply", found[0])
            if faces[key] is None:
                skipped.add(key)
                continue
            out_name = f"{name}-sealed"
            out = dst / "sequences" / out_name
            splits[split].append(out_name)
            used[split].add(faces[key][0])
            if (out / "meta.json").exists():
                continue
            mesh_key, cut, sources, face, full = faces[key]
            # the full-resolution face takes the sequence's source ground truth
            vertices = source / "sequences" / name.rsplit("-d", 1)[0] / "vertices.npy" if full else seq / meta["vertices"]
            disp = np.load(vertices).astype(np.float64) - face.vertices[None]
            out.mkdir(parents=True, exist_ok=True)
            atomic_save_npy(out / "vertices.npy", (cut.vertices[None] + disp[:, sources]).astype(np.float32))
            m = dict(meta)
            m.update({"neutral": f"meshes/{mesh_key}.ply", "topology": mesh_key,
                      "audio": str((seq / meta["audio"]).resolve()),
                      "vertices": "vertices.npy", "sealed_from": meta["decimated_from"] if full else meta["neutral"]})
            atomic_write_text(out / "meta.json", json.dumps(m, indent=1))
    summary = {"format": "scantalk-generic", "version": 1, "name": "scantalk-synth-lowres-sealed",
               "splits": splits, "source": str(src),
               "full_resolution_faces": sorted({e[0].removesuffix("-sealed") for e in faces.values() if e and e[4]}),
               "skipped_faces": sorted(skipped),
               "val_faces": sorted(used["val"] - used["train"]),  # full resolution, not a training face
               "vertices": {k: read_mesh(dst / "meshes" / f"{k}.ply").num_vertices for k in sorted(used["train"] | used["val"])}}
    atomic_write_text(dst / "dataset.json", json.dumps(summary, indent=1))
    return summary
