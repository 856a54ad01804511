"""`scantalk head OUT.ply`: write a procedural face of our own (no third-party data needed)."""

from __future__ import annotations

import argparse
from pathlib import Path

from scantalk.errors import ExportError


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    from scantalk.data.synthetic.head import TRIANGULATIONS

    p = sub.add_parser(
        "head",
        help="write a procedural face mesh (to try scantalk without a mesh of your own)",
        description=(
            "Write a procedural face mask with a mouth opening, in the model frame (metres, y up, "
            "face looking +z), as OBJ, PLY, OFF or STL. Deterministic for a seed."
        ),
    )
    p.add_argument("output", type=Path, help="mesh file to write (.ply, .obj, .off, .stl)")
    p.add_argument("--seed", type=int, default=0, help="identity seed (default 0: the default face)")
    p.add_argument("--resolution", type=int, default=5000, help="approximate vertex count (default 5000)")
    p.add_argument("--triangulation", choices=list(TRIANGULATIONS), default="grid", help="triangulation style")
    p.add_argument("--closed-mouth", action="store_true", help="lips joined (no mouth opening), like many scans")
    p.add_argument("--overwrite", action="store_true", help="replace an existing file")
    return p


def run(args: argparse.Namespace) -> int:
    from scantalk.data.synthetic.head import procedural_head
    from scantalk.geometry.io import write_mesh

    if args.output.exists() and not args.overwrite:
        raise ExportError(f"{args.output}: already exists; pass --overwrite to replace it")
    mesh = procedural_head(seed=args.seed, resolution=args.resolution, triangulation=args.triangulation,
                           mouth_opening=not args.closed_mouth)
    write_mesh(args.output, mesh)
    print(f"wrote {args.output}: {mesh.num_vertices} vertices, {mesh.num_faces} faces (metres, y up, +z front)")
    return 0
