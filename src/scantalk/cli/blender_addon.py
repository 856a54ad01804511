"""`scantalk blender-addon OUT.zip`: write the Blender add-on as an installable zip."""

from __future__ import annotations

import argparse
import io
import zipfile
from importlib import resources
from pathlib import Path

from scantalk.errors import ExportError

#: the add-on's module name inside Blender (the top folder of the zip)
ADDON_MODULE = "scantalk_blender"


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "blender-addon",
        help="write the Blender add-on (an installable .zip)",
        description=(
            "Write the scantalk add-on for Blender 4.2-4.5 as a zip: install it in Blender with "
            "Edit > Preferences > Add-ons > Install from Disk, enable 'scantalk', and use the "
            "3D view sidebar (N) > scantalk, or bpy.ops.scantalk.animate(...). The add-on runs "
            "scantalk inside Blender when it is importable there, otherwise this install's Python "
            "(set it in the add-on preferences if `scantalk` is not on PATH)."
        ),
    )
    p.add_argument("output", type=Path, help="zip file to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing file")
    return p


def addon_zip_bytes() -> bytes:
    """The add-on zip: ``scantalk_blender/*.py`` from :mod:`scantalk.integrations.blender`."""
    src = resources.files("scantalk.integrations").joinpath("blender")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for entry in sorted(src.iterdir(), key=lambda e: e.name):
            if entry.name.endswith(".py"):
                zf.writestr(f"{ADDON_MODULE}/{entry.name}", entry.read_bytes())
    return buf.getvalue()


def write_addon_zip(output: Path, *, overwrite: bool = False) -> Path:
    """Write the add-on zip to ``output`` atomically."""
    from scantalk.atomic import atomic_write_bytes

    if output.suffix.lower() != ".zip":
        raise ExportError(f"{output}: the add-on is written as a .zip")
    if output.exists() and not overwrite:
        raise ExportError(f"{output}: already exists; pass --overwrite to replace it")
    if not output.parent.is_dir():
        raise ExportError(f"{output}: the folder {output.parent} does not exist")
    return atomic_write_bytes(output, addon_zip_bytes())


def run(args: argparse.Namespace) -> int:
    out = write_addon_zip(args.output, overwrite=args.overwrite)
    print(f"wrote {out}: install it in Blender (Preferences > Add-ons > Install from Disk) and enable 'scantalk'")
    return 0
