"""Where the default model's procedural LVE is lost: what speech can determine, and what the decoder can draw.

    python scripts/lve_ceiling.py [--model DIR] [--steps 100] --json docs/experiments/lve_ceiling.json

On the procedural test split of the recipe's ``scantalk synth`` dataset (``runs/default/data``):

* **phones, neutral style**: the dataset's own rig driven by each sequence's true phones with the
  neutral speaking style (:class:`scantalk.data.synthetic.articulation.Style` defaults) instead of the
  sequence's random one (gains, lead, jitter, coarticulation). Everything in it is determined by the
  phones and their timing, which the speech carries; its LVE is what a model that read the phones
  perfectly but not the speaker's style would get (every test sequence of every family).
* **decoder, best latent**: the model's mesh encoder and decoder with the speech path bypassed: a
  free per-frame latent optimised (Adam, cosine schedule) to fit the ground truth (MSE + 5 x lip MSE).
  Its LVE bounds what ANY speech path could get out of this decoder on that face (one sequence per
  seen-topology family, 24 speech frames after the leading silence, to keep the CPU cost low).

Both are shown beside the static face and the model on the same frames (LVE in mm^2). ``--overfit``
instead fits the mesh encoder's and decoder's weights together with the latent to each sequence:
whether the architecture can draw the motion at all.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

from default_model_eval import family  # noqa: E402

WINDOW = slice(12, 36)  # 24 frames after the synthesiser's 0.3 s of leading silence (30 fps)
STEPS = 100  # of the free latent: its LVE settles within a few dozen steps (40 and 300 steps gave nearly the same)


def _lve(pred: np.ndarray, gt: np.ndarray, template: np.ndarray, lip: np.ndarray, upper: np.ndarray) -> float:
    from scantalk.evaluate.metrics import compute_metrics

    m = compute_metrics([pred.astype(np.float32)], [gt.astype(np.float32)], [template.astype(np.float32)], lip, upper)
    return float(m["lve"]) * 1e6


def _model_name(model_dir: Path) -> str:
    return str(model_dir.relative_to(ROOT)) if model_dir.is_relative_to(ROOT) else str(model_dir)


def _rest(model, geom: torch.Tensor, ops, template: torch.Tensor) -> torch.Tensor:  # noqa: ANN001
    """(V, 3) what inference subtracts from every frame (zeros without a rest latent)."""
    rest = model.rest_displacement(geom, ops)
    return torch.zeros_like(template) if rest is None else rest


def phones_neutral_style(data: Path, shared: Path) -> dict:
    """Per family: LVE of the static face and of the rig driven by the true phones in the neutral style."""
    from scantalk.data.datasets import GenericDataset
    from scantalk.data.synthetic.articulation import phones_to_tracks
    from scantalk.data.synthetic.generate import SynthConfig, _animate, build_identities
    from scantalk.geometry.regions import find_lip_and_upper_regions

    meta = json.loads((data / "dataset.json").read_text())
    c = dict(meta["generator"]["config"])
    c.update(out=Path(c["out"]), shared_dir=shared, progress=False, identities=tuple(c["identities"]),
             procedural_resolution=tuple(c["procedural_resolution"]))
    if c.get("head_motion"):
        raise SystemExit(f"{data}: generated with head motion ({c['head_motion']} deg): the rig alone does not give its truth")
    by_key = {i.key: i for i in build_identities(SynthConfig(**c), shared)}
    ds = GenericDataset(data)
    index = {n: i for i, n in enumerate(ds.names)}
    out: dict = {}
    for split in ("test_seen_topology", "test_unseen_topology"):
        for n in meta["splits"].get(split, []):
            m = json.loads((data / "sequences" / n / "meta.json").read_text())
            seq = ds[index[n]]
            ident = by_key[m["identity"]["key"]]
            gt = seq.vertices.astype(np.float64)
            phones = [(p["phone"], p["start"], p["end"]) for p in m["phonemes"]]
            tracks = phones_to_tracks(phones, len(gt), float(m["fps"]), alphabet=m.get("phoneme_alphabet", "espeak"))
            neutral = _animate(ident, by_key, tracks, shared).astype(np.float64)
            r = find_lip_and_upper_regions(seq.template.astype(np.float64), seq.faces)
            g = out.setdefault(family(n), {"sequences": 0, "frames": 0, "static": 0.0, "phones_neutral_style": 0.0})
            t = len(gt)
            g["sequences"] += 1
            g["frames"] += t
            g["static"] += _lve(np.repeat(seq.template[None], t, 0), gt, seq.template, r.lip_idx, r.upper_idx) * t
            g["phones_neutral_style"] += _lve(neutral, gt, seq.template, r.lip_idx, r.upper_idx) * t
    for g in out.values():
        g["static"] /= g["frames"]
        g["phones_neutral_style"] /= g["frames"]
    return out


def decoder_best_latent(model_dir: Path, data: Path, steps: int, *, train_weights: bool = False) -> dict:
    """Per seen-topology family (its first test sequence): static, model and best-latent LVE on WINDOW.
    ``train_weights`` also fits the mesh encoder's and decoder's weights to that one sequence (Adam,
    lr 1e-3): whether this architecture can draw the motion at all, trained as hard as possible."""
    from scantalk.data.datasets import GenericDataset
    from scantalk.geometry.cache import get_operators
    from scantalk.geometry.regions import find_lip_and_upper_regions
    from scantalk.nn.checkpoint import load_model
    from scantalk.nn.diffusion_net import TorchOperators

    model = load_model(model_dir).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    mc = model.config
    shipped = {k: v.detach().clone() for k, v in model.state_dict().items()} if train_weights else {}
    meta = json.loads((data / "dataset.json").read_text())
    ds = GenericDataset(data)
    index = {n: i for i, n in enumerate(ds.names)}
    first: dict[str, str] = {}
    for n in meta["splits"]["test_seen_topology"]:
        first.setdefault(family(n), n)
    out: dict = {}
    for fam, n in sorted(first.items()):
        t0 = time.perf_counter()
        seq = ds[index[n]]
        tpl = seq.template.astype(np.float64)
        ops = TorchOperators.from_surface(get_operators(tpl, seq.faces, int(mc.k_eig), method=mc.operator_method,
                                                        eps_mode=mc.eps_mode), dtype=torch.float32)
        tt = torch.tensor(tpl, dtype=torch.float32)
        gt_np = seq.vertices[WINDOW].astype(np.float32)
        gt = torch.tensor(gt_np)
        with torch.no_grad():
            geom = model.encoder(tt[None], ops)[0]
            z0 = model.encode_audio(torch.tensor(seq.audio, dtype=torch.float32)[None], len(seq.vertices))[0][WINDOW]
            rest = _rest(model, geom, ops, tt)
        r = find_lip_and_upper_regions(tpl, seq.faces)
        lip = torch.as_tensor(r.lip_idx)
        with torch.no_grad():
            pred0 = (tt[None] + model.decode(geom, z0, ops) - rest[None]).numpy()
        z = z0.clone().requires_grad_(True)
        groups = [{"params": [z], "lr": 0.1}]
        if train_weights:
            weights = [*model.encoder.parameters(), *model.decoder.parameters()]
            for p in weights:
                p.requires_grad_(True)
            groups.append({"params": weights, "lr": 1e-3})
        opt = torch.optim.Adam(groups)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
        for _ in range(steps):
            if train_weights:
                geom = model.encoder(tt[None], ops)[0]
                rest = _rest(model, geom, ops, tt)
            d = tt[None] + model.decode(geom, z, ops) - rest[None] - gt
            loss = (d ** 2).sum(-1).mean() + 5.0 * (d[:, lip] ** 2).sum(-1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        with torch.no_grad():
            best = (tt[None] + model.decode(geom, z, ops) - rest[None]).numpy()
        if train_weights:  # the next family starts from the shipped weights again
            model.load_state_dict(shipped)
            for p in weights:
                p.requires_grad_(False)
        t = len(gt_np)
        out[fam] = {"sequence": n, "frames": t,
                    "static": _lve(np.repeat(seq.template[None], t, 0), gt_np, seq.template, r.lip_idx, r.upper_idx),
                    "model": _lve(pred0, gt_np, seq.template, r.lip_idx, r.upper_idx),
                    "decoder_best_latent": _lve(best, gt_np, seq.template, r.lip_idx, r.upper_idx),
                    "seconds": time.perf_counter() - t0}
        print(f"{fam}: {out[fam]}", flush=True)
    return out


def measure(model_dir: Path, data: Path, shared: Path, steps: int = STEPS) -> dict:
    """Both measurements, as ``quality.json["lve_ceiling"]`` and ``--json`` hold them (LVE in mm^2)."""
    return {"model": _model_name(model_dir),
            "data": "the procedural test split of runs/default/data (scripts/train_default_model.py --stage synth)",
            "lve_unit": "mm^2", "decoder_window_frames": [WINDOW.start, WINDOW.stop], "decoder_steps": steps,
            "phones_neutral_style": phones_neutral_style(data, shared),
            "decoder_best_latent": decoder_best_latent(model_dir, data, steps)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=ROOT / "src" / "scantalk" / "assets" / "default_model")
    ap.add_argument("--data", type=Path, default=ROOT / "runs" / "default" / "data")
    ap.add_argument("--shared", type=Path, default=ROOT.parent / "shared")
    ap.add_argument("--steps", type=int, default=STEPS, help="optimiser steps of the free latent")
    ap.add_argument("--overfit", action="store_true",
                    help="instead: fit the mesh encoder's and decoder's weights too, to each one sequence (capacity check)")
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--note", default="", help="with --overfit: what the run is, stored with the numbers")
    args = ap.parse_args()
    if args.overfit:
        fitted = decoder_best_latent(args.model, args.data, args.steps, train_weights=True)
        args.json.write_text(json.dumps({"note": args.note, "model": _model_name(args.model), "lve_unit": "mm^2",
                                         "decoder_steps": args.steps,
                                         "decoder_window_frames": [WINDOW.start, WINDOW.stop],
                                         "encoder_decoder_fitted": fitted}, indent=1) + "\n")
        _print_decoder_table(fitted, "encoder + decoder + latent fitted")
        return 0
    result = measure(args.model, args.data, args.shared, args.steps)
    args.json.write_text(json.dumps(result, indent=1) + "\n")
    print("| family | static | phones, neutral style | ratio |")
    print("|---|---:|---:|---:|")
    for fam, g in sorted(result["phones_neutral_style"].items()):
        print(f"| {fam} | {g['static']:.2f} | {g['phones_neutral_style']:.2f} | {g['phones_neutral_style'] / g['static']:.2f} |")
    print()
    _print_decoder_table(result["decoder_best_latent"], "decoder, best latent")
    return 0


def _print_decoder_table(rows: dict, what: str) -> None:
    print(f"| family ({WINDOW.stop - WINDOW.start} speech frames) | static | model | {what} | / static |")
    print("|---|---:|---:|---:|---:|")
    for fam, g in rows.items():
        print(f"| {fam} | {g['static']:.2f} | {g['model']:.2f} | {g['decoder_best_latent']:.2f} | "
              f"{g['decoder_best_latent'] / g['static']:.2f} |")


if __name__ == "__main__":
    sys.exit(main())
