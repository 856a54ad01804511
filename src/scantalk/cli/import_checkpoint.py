"""`scantalk import-checkpoint REF.pth.tar OUT_DIR`: convert a published ScanTalk checkpoint to our format."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "import-checkpoint",
        help="convert the authors' released ScanTalk .pth.tar into a scantalk checkpoint directory",
        description=(
            "Read a published ScanTalk checkpoint (e.g. scantalk_mse.pth.tar, a torch.save dict with "
            "'autoencoder_state_dict') safely with torch.load(weights_only=True), rename HuBERT's legacy "
            "weight-norm keys, rebuild the architecture from the tensor shapes (no hub download: the file "
            "holds every HuBERT weight) and write OUT_DIR/config.json + model.safetensors + README.md. "
            "Use the result with `scantalk animate --model OUT_DIR` or scantalk.load_model(OUT_DIR)."
        ),
    )
    p.add_argument("reference", type=Path, help="published checkpoint (.pth.tar)")
    p.add_argument("out_dir", type=Path, help="output checkpoint directory")
    p.add_argument("--force", action="store_true", help="replace a checkpoint already in OUT_DIR")
    p.add_argument("--attention-heads", type=int, default=None,
                   help="HuBERT attention heads, if not hidden_size/64 (12 for hubert-base)")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    return p


def run(args: argparse.Namespace) -> int:
    from scantalk.nn.checkpoint import CONFIG_NAME, import_reference_checkpoint

    out = import_reference_checkpoint(args.reference, args.out_dir, num_attention_heads=args.attention_heads,
                                      overwrite=args.force)
    doc = json.loads((out / CONFIG_NAME).read_text(encoding="utf-8"))
    summary = {"output": str(out), "num_parameters": doc.get("num_parameters"),
               "sha256": doc.get("extra", {}).get("sha256"), "latent": doc["model"]["latent"],
               "audio_hidden_size": doc["model"]["audio"]["hf_config"].get("hidden_size")}
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(f"wrote {out} ({summary['num_parameters']:,} parameters, HuBERT hidden "
              f"{summary['audio_hidden_size']}); load it with scantalk.load_model({str(out)!r})")
    return 0
