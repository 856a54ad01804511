"""Compare default-model candidates by their ``quality.json`` (written by ``scripts/train_default_model.py``).

    python scripts/compare_model_quality.py NAME=quality.json [NAME=quality.json ...] --json OUT.json [--note TEXT]

For each candidate: every issue-9 target as the model card states it (``default_model_card.targets``:
measured value and met / missed), and per procedural test family the model's LVE (mm^2) and MVE (mm)
beside the static face's, and the predicted / true lip-gap spread. The table printed and the JSON
hold the same numbers; the first candidate is the reference of the "change" columns.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from default_model_card import targets


def summarise(quality: dict) -> dict:
    """The targets and the per-family procedural scores of one ``quality.json``."""
    fams = {}
    for split, rows in quality["procedural"].items():
        for fam, r in rows.items():
            fams[fam] = {"split": split, "sequences": r["sequences"], "lve_mm2": r["model"]["lve_mm2"],
                         "static_lve_mm2": r["static"]["lve_mm2"], "mve_mm": r["model"]["mve_mm"],
                         "static_mve_mm": r["static"]["mve_mm"], "gap_std_ratio": r["gap_std_ratio"]}
    ts = targets(quality)
    return {"targets": [{k: t[k] for k in ("name", "value", "met")} for t in ts],
            "targets_met": sum(t["met"] for t in ts), "families": fams,
            # the mesh decoder's reach (scripts/lve_ceiling.py): best-latent LVE / static, per family
            "decoder_best_latent_vs_static": {f: g["decoder_best_latent"] / g["static"] for f, g in
                                              quality.get("lve_ceiling", {}).get("decoder_best_latent", {}).items()},
            "training_steps": quality.get("training", {}).get("steps"),
            "selected_step": quality.get("training", {}).get("best_step")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("candidates", nargs="+", help="NAME=quality.json")
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--note", default="", help="what the candidates are, stored with the numbers")
    a = ap.parse_args()
    out: dict = {"note": a.note, "candidates": {}}
    for spec in a.candidates:
        name, _, path = spec.partition("=")
        out["candidates"][name] = summarise(json.loads(Path(path).read_text()))
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(out, indent=1) + "\n")
    names = list(out["candidates"])
    cands = [out["candidates"][n] for n in names]
    print("| target | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for i, t in enumerate(cands[0]["targets"]):
        cells = [f"{c['targets'][i]['value']} ({'met' if c['targets'][i]['met'] else 'missed'})" for c in cands]
        print(f"| {t['name']} | " + " | ".join(cells) + " |")
    print("| targets met | " + " | ".join(str(c["targets_met"]) for c in cands) + " |")
    print()
    print("| family | " + " | ".join(f"{n}: LVE / static, MVE / static, gap std" for n in names) + " |")
    print("|---|" + "---|" * len(names))
    for fam in sorted(cands[0]["families"]):
        cells = []
        for c in cands:
            f = c["families"][fam]
            cells.append(f"{f['lve_mm2']:.2f} / {f['static_lve_mm2']:.2f}, {f['mve_mm']:.3f} / {f['static_mve_mm']:.3f}, "
                         f"{f['gap_std_ratio']:.2f}")
        print(f"| {fam} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
