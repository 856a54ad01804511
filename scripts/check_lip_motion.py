"""Pilot check: does a checkpoint's lip gap move like the ground truth on held-out procedural sequences?

    python scripts/check_lip_motion.py CHECKPOINT [--data runs/default/data] [--n 3]

Prints, per validation sequence (full resolution), the lip-gap range above rest (mm) and the
standard deviation of the gap over time, predicted and true, and their correlation.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> int:
    import default_model_eval as ev

    from scantalk.data.datasets import GenericDataset
    from scantalk.evaluate.lipsync import lip_gap, lip_vertices
    from scantalk.nn.checkpoint import load_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--data", type=Path, default=Path("runs/default/data"))
    ap.add_argument("--n", type=int, default=3)
    args = ap.parse_args()
    model = load_model(args.checkpoint).eval()
    ds = GenericDataset(args.data)
    val = json.loads((args.data / "dataset.json").read_text())["splits"]["val"]
    idx = {n: i for i, n in enumerate(ds.names)}
    for name in val[:: max(1, len(val) // args.n)][: args.n]:
        seq = ds[idx[name]]
        tpl = seq.template.astype(np.float64)
        lips = lip_vertices(tpl, seq.faces)
        pred = tpl[None] + ev.predict(model, tpl, seq.faces, seq.audio, cut=ev.model_input(tpl, seq.faces))
        T = min(len(pred), len(seq.vertices))
        gp = lip_gap(pred[:T], lips.upper, lips.lower) * 1000
        gt = lip_gap(seq.vertices[:T], lips.upper, lips.lower) * 1000
        r = float(np.corrcoef(gp, gt)[0, 1]) if gp.std() > 1e-9 else 0.0
        print(f"{name}: gap range pred {gp.max() - gp.min():.2f} mm, true {gt.max() - gt.min():.2f} mm; "
              f"std pred {gp.std():.2f}, true {gt.std():.2f}; r {r:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
