"""Measurements of the default model for its card (``quality.json``): each beside its baselines.

- ``procedural``: held-out procedural test sequences (test voices, sentences, identities; seen and
  unseen topologies), per family: LVE / MVE / FDD of the model, of the static face, of the time-mean
  of the model's own output and of the model on mismatched audio (another test sequence's speech);
  the predicted / ground-truth lip-gap standard deviation.
- ``real_speech``: real recordings with forced phone alignments on real meshes (model frame):
  :mod:`scantalk.evaluate.lipsync` scores of the model, the static face, the time-mean of the
  output, the model's output for another clip (mismatched audio), a voice-activity signal and the
  procedural rig driven by the true alignment (the oracle); and stillness (silence drift, motion
  outside the mouth/jaw region, open-mesh borders).
- ``speed``: seconds of ``predict`` per second of audio on FLAME_sample, this model and the
  previous one side by side, with the load average.

Real clips are used for evaluation only, never for training or model selection.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from scantalk.data.alignments import PhoneInterval, read_phone_alignment
from scantalk.data.audio import load_audio
from scantalk.data.synthetic.articulation import phones_to_tracks
from scantalk.data.synthetic.rig import FaceRig, boundary_loops
from scantalk.evaluate.lipsync import LipVertices, lip_gap, lip_vertices, pool_scores, score_gap, voice_activity
from scantalk.geometry.mesh import Mesh

SAMPLE_RATE = 16000
FPS = 30.0

#: (label, path under shared/data/meshes, lip kind, clips, role); the CPU budget of the evaluation
#: puts all clips on the two target meshes and fewer on the others (the raw scan is 47k vertices)
REAL_MESHES = [
    ("FLAME_sample", "flame/FLAME_sample.ply", "inner", "all", "FLAME topology (seen), inner lips"),
    ("FLAME_sample_remeshed", "flame/FLAME_sample_remeshed.ply", "outer", "all", "unseen topology, outer-lip midpoints"),
    ("BIWI_6 M6", "biwi6_templates/M6.obj", "auto", "short", "BIWI_6 test subject"),
    ("Multiface 20181017", "multiface_templates/20181017.ply", "auto", "short", "Multiface test subject"),
    ("thanos", "other_topologies/thanos.ply", "auto", "short", "unseen stylised topology"),
    ("head_scan_47k", "scans/head_scan_47k.obj", "auto", "short", "raw scan, lips closed"),
]
SHORT_CLIPS = {
    "voca_test_sentence": "voca_test_sentence.wav",
    "meshtalk_example_sentence": "meshtalk_example_sentence.wav",
    "scantalk_photo": "scantalk_photo.wav",
}
#: the LibriSpeech read speech (13.9-16.8 s each), on the two target meshes only (CPU budget)
LONG_CLIPS = {
    "librispeech_198-209-0000": "librispeech_198-209-0000.ogg",
    "librispeech_3436-172162-0000": "librispeech_3436-172162-0000.ogg",
    "librispeech_5703-47212-0000": "librispeech_5703-47212-0000.ogg",
}


def model_input(template: np.ndarray, faces: np.ndarray, mouth_cut: bool = True):
    """The mouth cut ``scantalk animate`` makes on this model-frame face (None: the face as it is;
    ``mouth_cut=False``: as ``--no-mouth-cut``)."""
    from scantalk.geometry.face.cut import cut_mouth_open

    return cut_mouth_open(np.asarray(template, np.float64), faces) if mouth_cut else None


def predict(model, template: np.ndarray, faces: np.ndarray, waveform: np.ndarray, fps: float = FPS,
            cut=None) -> np.ndarray:
    """(T, V, 3) model-frame displacements (metres), as ``scantalk animate`` computes them; ``cut``:
    the face's :func:`model_input` (computed once per face by the caller)."""
    try:
        from scantalk.nn.inference import predict_displacements
    except ImportError:
        from scantalk.animate import predict_displacements

    if cut is None:
        disp, _ = predict_displacements(model, np.asarray(template, np.float64), faces, waveform, fps)
    else:
        disp = cut.merge(predict_displacements(model, cut.vertices, cut.faces, waveform, fps)[0])
    return np.asarray(disp, dtype=np.float64)


def model_frame_mesh(path: Path) -> Mesh:
    """The mesh as the model sees it (repaired, put in the model frame), as ``scantalk animate`` does."""
    from scantalk.geometry.align import estimate_alignment
    from scantalk.geometry.io import read_mesh
    from scantalk.geometry.repair import repair_mesh

    work = repair_mesh(read_mesh(path)).mesh
    align = estimate_alignment(work.vertices, work.faces)
    return Mesh(align.alignment.to_model(work.vertices), work.faces)


# ------------------------------------------------------------------------------------------ stillness


def regions(mesh: Mesh, rig: FaceRig, lips: LipVertices) -> dict[str, np.ndarray]:
    """Vertex sets for the stillness scores: lips, the mouth/jaw region (rig fields > 2 %), the
    open-mesh border (boundary loops other than the mouth opening, eyes included)."""
    mouth_jaw = (rig.w_jaw > 0.02) | (rig.w_mouth > 0.02) | (rig.w_upper > 0.02) | (rig.w_lower > 0.02)
    mouth_ids = set(np.asarray(rig.mouth.upper).tolist()) | set(np.asarray(rig.mouth.lower).tolist())
    border = [loop for loop in boundary_loops(mesh.faces) if not (set(loop.tolist()) & mouth_ids)]
    border_ids = np.unique(np.concatenate(border)) if border else np.zeros(0, np.int64)
    return {"lips": np.union1d(lips.upper, lips.lower), "outside": np.flatnonzero(~mouth_jaw), "border": border_ids}


def stillness(disp: np.ndarray, phones: list[PhoneInterval], reg: dict[str, np.ndarray]) -> dict[str, float]:
    """Silence drift and off-mouth motion of one prediction (mm)."""
    T = disp.shape[0]
    norm = np.linalg.norm(disp, axis=-1) * 1000.0  # (T, V) mm
    speech = voice_activity(phones, FPS, T) > 0
    motion = norm[speech].max(axis=0) if speech.any() else norm.max(axis=0)  # per-vertex, mm
    lips = float(motion[reg["lips"]].max())
    return {
        "silence_mean_mm": float(norm[~speech].mean()) if (~speech).any() else float("nan"),
        "frame0_mean_mm": float(norm[0].mean()),
        "lips_motion_mm": lips,
        "outside_p95_mm": float(np.percentile(motion[reg["outside"]], 95)) if reg["outside"].size else 0.0,
        "border_max_mm": float(motion[reg["border"]].max()) if reg["border"].size else 0.0,
        "border_vertices": float(reg["border"].size),
    }


# ------------------------------------------------------------------------------------------ real speech


def _fit(signal: np.ndarray, T: int) -> np.ndarray:
    """Tile / crop a (T', ...) array to T frames (mismatched-audio baseline)."""
    reps = int(np.ceil(T / signal.shape[0]))
    return np.concatenate([signal] * reps)[:T]


def real_speech(model, shared: Path, *, log=print, mouth_cut: bool = True, only: tuple[str, ...] = ()) -> dict:
    """Lip-sync scores and stillness on the real meshes (see the module docstring); ``only``: these labels."""
    audio_dir = shared / "data" / "audio"
    out: dict = {}
    for label, rel, kind, which, role in REAL_MESHES:
        if only and label not in only:
            continue
        t0 = time.perf_counter()
        mesh = model_frame_mesh(shared / "data" / "meshes" / rel)
        rig = FaceRig.build(mesh)
        lips = lip_vertices(mesh.vertices, mesh.faces, kind)
        reg = regions(mesh, rig, lips)
        cut = model_input(mesh.vertices, mesh.faces, mouth_cut)
        clips = {"all": {**SHORT_CLIPS, **LONG_CLIPS}, "short": SHORT_CLIPS}[which]
        gaps, phones_of, still = {}, {}, {}
        for clip, fname in clips.items():
            phones = read_phone_alignment(audio_dir / "alignments" / f"{clip}.tsv")
            wav = load_audio(audio_dir / fname, SAMPLE_RATE)
            disp = predict(model, mesh.vertices, mesh.faces, wav, cut=cut)
            gaps[clip] = lip_gap(mesh.vertices[None] + disp, lips.upper, lips.lower)
            phones_of[clip] = phones
            still[clip] = stillness(disp, phones, reg)
        names = list(clips)
        rows: dict = {}
        for i, clip in enumerate(names):
            phones, g = phones_of[clip], gaps[clip]
            T = g.size
            tracks = phones_to_tracks([(p.phone, p.start, p.end) for p in phones], T, FPS, alphabet="arpabet")
            oracle = lip_gap(rig.animate(tracks), lips.upper, lips.lower)
            other = names[(i + 1) % len(names)]
            rest_gap = float(lip_gap(mesh.vertices[None], lips.upper, lips.lower)[0])
            oracle_scores = score_gap(oracle, phones, FPS, mouth_width=lips.width)
            # voice activity: open by the oracle's open-vowel opening while anyone speaks
            amp = max(oracle_scores["opening_mm"], 1.0) / 1000.0
            va = rest_gap + amp * voice_activity(phones, FPS, T)
            rows[clip] = {
                "model": score_gap(g, phones, FPS, mouth_width=lips.width),
                "static": score_gap(np.full(T, rest_gap), phones, FPS, mouth_width=lips.width),
                "time_mean": score_gap(np.full(T, g.mean()), phones, FPS, mouth_width=lips.width),
                "mismatched_audio": (score_gap(_fit(gaps[other], T), phones, FPS, mouth_width=lips.width)
                                     if other != clip else None),
                "voice_activity": score_gap(va, phones, FPS, mouth_width=lips.width),
                "oracle": oracle_scores,
                "stillness": still[clip],
            }
        pooled = {k: pool_scores([rows[c][k] for c in names if rows[c][k] is not None])
                  for k in ("model", "static", "time_mean", "mismatched_audio", "voice_activity", "oracle")}
        st = {k: float(np.mean([still[c][k] for c in names])) for k in still[names[0]]}
        st["silence_mean_mm_max"] = float(np.nanmax([still[c]["silence_mean_mm"] for c in names]))
        st["outside_ratio"] = float(np.max([still[c]["outside_p95_mm"] / max(still[c]["lips_motion_mm"], 1e-9)
                                            for c in names]))
        st["border_ratio"] = float(np.max([still[c]["border_max_mm"] / max(still[c]["lips_motion_mm"], 1e-9)
                                           for c in names]))
        out[label] = {"mesh": rel, "role": role, "lips": lips.kind, "vertices": int(mesh.num_vertices),
                      "mouth_width_mm": lips.width * 1000.0, "clips": rows, "pooled": pooled, "stillness": st,
                      "seconds": time.perf_counter() - t0}
        log(f"real speech {label}: {json.dumps(pooled['model'])} ({time.perf_counter() - t0:.0f} s)")
    return out


def mouth_cut_effect(model, shared: Path, *, log=print) -> dict:
    """On the real meshes that ``scantalk animate`` cuts open (no mouth opening, a level lip contact
    line), the pooled real-speech scores without the cut (``--no-mouth-cut``) and the cut's size."""
    out: dict = {}
    for label, rel, *_ in REAL_MESHES:
        mesh = model_frame_mesh(shared / "data" / "meshes" / rel)
        cut = model_input(mesh.vertices, mesh.faces)
        if cut is not None:
            plain = real_speech(model, shared, log=log, mouth_cut=False, only=(label,))[label]
            out[label] = {"cut": cut.to_dict(), "without_cut": plain["pooled"]}
    return out


# ------------------------------------------------------------------------------------------ procedural


def family(name: str) -> str:
    """``00409_biwi6-F8-decimated`` -> ``biwi6/decimated``; ``00012_vocaset-FaceTalk_x`` -> ``vocaset``."""
    rest = name.split("_", 1)[1] if "_" in name else name
    parts = rest.split("-")
    if len(parts) > 1 and parts[-1] in ("decimated", "random", "remeshed", "subdivided", "jitter"):
        return f"{parts[0]}/{parts[-1]}"
    return parts[0]


def procedural(model, data: Path, *, per_family: int = 0, log=print) -> dict:
    """LVE / MVE / FDD and the lip-gap spread per family on the test splits, with the baselines
    (``per_family`` sequences of each family; 0 = all of them). The unseen-topology split also holds
    ``<family>/sealed``: the seen-topology test sequences on their face with the mouth slit zipped
    shut (:func:`scantalk.data.synthetic.transfer.seal_mouth`), scored on the same lip region."""
    from scantalk.data.datasets import GenericDataset
    from scantalk.data.synthetic.transfer import seal_mouth
    from scantalk.evaluate.metrics import compute_metrics
    from scantalk.geometry.regions import find_lip_and_upper_regions

    meta = json.loads((data / "dataset.json").read_text())
    ds = GenericDataset(data)
    index = {n: i for i, n in enumerate(ds.names)}
    out: dict = {}
    for split in ("test_seen_topology", "test_unseen_topology"):
        names = [n for n in meta["splits"].get(split, []) if n in index]
        by_fam: dict[str, list[str]] = {}
        for n in names:
            by_fam.setdefault(family(n), []).append(n)
        if split == "test_unseen_topology":
            # the seen-topology test faces with their mouth slit zipped shut: the slit-free topology of
            # raw scans and remeshes, with the exact ground truth (same vertices)
            for n in meta["splits"].get("test_seen_topology", []):
                if n in index:
                    by_fam.setdefault(f"{family(n)}/sealed", []).append(n)
        # the sealed families last, so that the others keep their mismatched-audio pairing
        order = sorted(by_fam, key=lambda fam: (fam.endswith("/sealed"), fam))
        chosen = [(fam, n) for fam in order for n in (by_fam[fam][:per_family] if per_family > 0 else by_fam[fam])]
        audio_pool = [ds[index[n]].audio for _, n in chosen[:8]]
        res: dict = {}
        masks: dict = {}
        inputs: dict = {}  # (topology, sealed) -> (faces, mouth cut), once per face
        for k, (fam, n) in enumerate(chosen):
            seq = ds[index[n]]
            tpl = seq.template.astype(np.float64)
            key = (seq.topology, fam.endswith("/sealed"))
            if key not in inputs:
                faces = seal_mouth(Mesh(tpl, seq.faces)).faces if key[1] else seq.faces
                inputs[key] = (faces, model_input(tpl, faces))
            faces, cut = inputs[key]
            if seq.topology not in masks:
                r = find_lip_and_upper_regions(tpl, seq.faces)
                masks[seq.topology] = (r.lip_idx, r.upper_idx, lip_vertices(tpl, seq.faces))
            lip, up, lips = masks[seq.topology]
            gt = seq.vertices.astype(np.float64)
            pred = tpl[None] + predict(model, tpl, faces, seq.audio, cut=cut)
            T = min(len(pred), len(gt))
            pred, gt = pred[:T], gt[:T]
            other = audio_pool[(k + 3) % len(audio_pool)]
            other = np.resize(other, seq.audio.shape[0]).astype(np.float32)  # tiles / crops
            mism = (tpl[None] + predict(model, tpl, faces, other, cut=cut))[:T]
            outs = {"model": pred, "static": np.repeat(tpl[None], T, 0), "time_mean": np.repeat(pred.mean(0, keepdims=True), T, 0),
                    "mismatched_audio": mism}
            g = res.setdefault(fam, {"sequences": 0, "frames": 0, **{b: {"lve": 0.0, "mve": 0.0, "fdd": 0.0} for b in outs},
                                     "gap_var_pred": 0.0, "gap_var_gt": 0.0, "cut_open": 0})
            g["sequences"] += 1
            g["cut_open"] += int(cut is not None)  # sequences whose face was cut open for the model
            g["frames"] += T
            for b, o in outs.items():
                m = compute_metrics([o.astype(np.float32)], [gt.astype(np.float32)], [seq.template], lip, up)
                g[b]["lve"] += float(m["lve"]) * T
                g[b]["mve"] += float(m["mve"]) * T
                g[b]["fdd"] += float(m["fdd"]) * T
            g["gap_var_pred"] += float(np.var(lip_gap(pred, lips.upper, lips.lower))) * T
            g["gap_var_gt"] += float(np.var(lip_gap(gt, lips.upper, lips.lower))) * T
        for fam, g in res.items():
            F = g["frames"]
            for b in ("model", "static", "time_mean", "mismatched_audio"):
                g[b] = {"lve_mm2": g[b]["lve"] / F * 1e6, "mve_mm": g[b]["mve"] / F * 1e3, "fdd_mm2": g[b]["fdd"] / F * 1e6}
            g["gap_std_ratio"] = float(np.sqrt(g.pop("gap_var_pred") / max(g.pop("gap_var_gt"), 1e-18)))
        out[split] = res
        log(f"procedural {split}: {len(chosen)} sequences")
    return out


# ------------------------------------------------------------------------------------------ rest calibration


def rest_offsets(model, shared: Path) -> dict:
    """Size (mm) of the rest displacement inference subtracts (``ScanTalkConfig.rest_latent``) on
    each real mesh: what the decoder would add to the face in silence without it."""
    import torch

    from scantalk.nn.inference import model_operators

    out: dict = {"rest_latent": bool(model.config.rest_latent)}
    if not model.config.rest_latent:
        return out
    for label, rel, *_ in REAL_MESHES:
        mesh = model_frame_mesh(shared / "data" / "meshes" / rel)
        tops = model.prepare_operators(model_operators(model, mesh.vertices, mesh.faces))
        with torch.inference_mode():
            geometry = model.encode_mesh(torch.as_tensor(mesh.vertices, dtype=torch.float32), tops)
            mag = np.linalg.norm(model.rest_displacement(geometry, tops).numpy(), axis=1) * 1000.0
        out[label] = {"mean_mm": float(mag.mean()), "max_mm": float(mag.max())}
    return out


# ------------------------------------------------------------------------------------------ speed


def speed(models: dict[str, object], shared: Path, repeats: int = 1) -> dict:
    """Seconds of prediction per second of audio on FLAME_sample with the VOCA test sentence."""
    mesh = model_frame_mesh(shared / "data" / "meshes" / "flame" / "FLAME_sample.ply")
    wav = load_audio(shared / "data" / "audio" / "voca_test_sentence.wav", SAMPLE_RATE)
    seconds = wav.shape[0] / SAMPLE_RATE
    out: dict = {"audio_s": seconds, "load_average": list(os.getloadavg())}
    cut = model_input(mesh.vertices, mesh.faces)
    for model in models.values():
        predict(model, mesh.vertices, mesh.faces, wav, cut=cut)  # warm-up (operators cached)
    ts: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(repeats):  # interleaved: the model timed first in a row was measured slower
        for name, model in models.items():
            t0 = time.perf_counter()
            predict(model, mesh.vertices, mesh.faces, wav, cut=cut)
            ts[name].append(time.perf_counter() - t0)
    for name in models:
        out[name] = {"seconds": min(ts[name]), "realtime_factor": min(ts[name]) / seconds}
    out["load_average_after"] = list(os.getloadavg())
    return out
