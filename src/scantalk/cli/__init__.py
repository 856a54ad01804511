"""The `scantalk` command line: one module per sub-command in this package.

Each sub-command module defines ``add_parser(subparsers) -> argparse.ArgumentParser``
and ``run(args) -> int``. Modules are imported when the parser is built, so every
command's ``--help`` documents every option.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from scantalk.errors import ScanTalkError

#: sub-command name -> module under scantalk.cli
COMMANDS: dict[str, str] = {
    "evaluate": "scantalk.cli.evaluate",
    "animate": "scantalk.cli.animate",
    "inspect": "scantalk.cli.inspect_cmd",
    "train": "scantalk.cli.train",
    "export": "scantalk.cli.export_cmd",
    "import-checkpoint": "scantalk.cli.import_checkpoint",
    "synth": "scantalk.cli.synth",
    "head": "scantalk.cli.head",
    "blender-addon": "scantalk.cli.blender_addon",
}


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every registered sub-command."""
    from scantalk import __version__

    parser = argparse.ArgumentParser(
        prog="scantalk",
        description="Speech-driven 3D face animation on any mesh topology (ScanTalk).",
    )
    parser.add_argument("--version", action="version", version=f"scantalk {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        p = module.add_parser(sub)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `scantalk` console script; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except ScanTalkError as exc:
        print(f"scantalk {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"scantalk {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
