"""`scantalk inspect MESH [--json]`: what a mesh is, what is wrong with it, what repair would change."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "inspect",
        help="report a mesh's size, units, components, boundary loops, defects and repair plan",
        description=(
            "Read a mesh (OBJ, PLY, OFF, STL) or point cloud (PLY, XYZ) and report its vertices and faces, "
            "bounding box and units guess, components, boundary loops, whether a mouth opening is likely, "
            "non-manifold edges and vertices, unreferenced and duplicate vertices, degenerate and duplicate "
            "faces, orientation consistency, and what `repair` would change. The first thing to run on "
            "your own scan."
        ),
    )
    p.add_argument("mesh", type=Path, help="mesh or point-cloud file")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--no-repair", action="store_true", help="do not dry-run the repair")
    return p


def run(args: argparse.Namespace) -> int:
    from scantalk.geometry.inspect import format_report, inspect_mesh
    from scantalk.geometry.io import read_mesh

    mesh = read_mesh(args.mesh)
    info = inspect_mesh(mesh, repair=not args.no_repair)
    if args.json:
        json.dump(info, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(format_report(info))
    return 0
