"""The `scantalk` command line: one module per sub-command in this package.

Each sub-command module defines ``add_parser(subparsers) -> argparse.ArgumentParser``
and ``run(args) -> int``. Only the module of the command being run is imported (so that
``scantalk --help`` and ``scantalk CMD --help`` start in a fraction of a second, without numpy or
torch); ``scantalk --help`` lists every command with its one-line :data:`SUMMARIES` entry, and
every command's own ``--help`` documents every option.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from scantalk._version import __version__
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
    "stream": "scantalk.cli.stream",
    "blender-addon": "scantalk.cli.blender_addon",
    "serve": "scantalk.cli.serve",
    "view": "scantalk.cli.view",
}
#: sub-command name -> the one-line help ``scantalk --help`` shows (the same text as each module's
#: ``add_parser(help=...)``; a test keeps the two equal).
SUMMARIES: dict[str, str] = {
    "evaluate": "LVE / MVE / FDD of predictions or of a model on a dataset split",
    "animate": "animate a face mesh from speech",
    "inspect": "report a mesh's size, units, components, boundary loops, defects and repair plan",
    "train": "train a model from a config file",
    "export": "convert an animation .npz (from `scantalk animate`) to OBJ/PLY, PC2, MDD, glTF, USD or MP4",
    "import-checkpoint": "convert the authors' released ScanTalk .pth.tar into a scantalk checkpoint directory",
    "synth": "write a procedural speech-synchronised face dataset (generic layout) with exact ground truth",
    "head": "write a procedural face mesh (to try scantalk without a mesh of your own)",
    "stream": "animate a face from live speech (a file in real time, raw PCM on stdin, or a microphone)",
    "blender-addon": "write the Blender add-on (an installable .zip)",
    "serve": "run the HTTP API and the web studio",
    "view": "play a saved animation (.npz or .glb) in the browser",
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The top-level parser: every sub-command in full, or only ``command`` in full (the others
    listed with their summary, without importing their modules)."""

    parser = argparse.ArgumentParser(
        prog="scantalk",
        description="Speech-driven 3D face animation on any mesh topology (ScanTalk).",
    )
    parser.add_argument("--version", action="version", version=f"scantalk {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        if command is not None and name != command:
            sub.add_parser(name, help=SUMMARIES[name])
            continue
        module = importlib.import_module(module_name)
        p = module.add_parser(sub)
        p.set_defaults(_run=module.run)
    return parser


def _command_of(argv: Sequence[str]) -> str | None:
    """The sub-command named in ``argv`` (the first token that is one), or None."""
    for token in argv:
        if token in COMMANDS:
            return token
        if not token.startswith("-"):
            return None
    return None


#: Options whose values are signed axes ("-y"), which argparse would otherwise take for an option.
AXIS_OPTIONS = ("--up", "--forward")
_AXES = {f"{sign}{axis}" for sign in "+-" for axis in "xyz"}


def join_axis_values(argv: Sequence[str]) -> list[str]:
    """``--forward -y`` -> ``--forward=-y`` so that the documented spelling parses."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        token = argv[i]
        if token in AXIS_OPTIONS and i + 1 < len(argv) and argv[i + 1].lower() in _AXES:
            out.append(f"{token}={argv[i + 1]}")
            i += 2
            continue
        out.append(token)
        i += 1
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `scantalk` console script; returns the process exit code."""
    tokens = join_axis_values(sys.argv[1:] if argv is None else list(argv))
    command = _command_of(tokens)
    parser = build_parser(command or "")
    args = parser.parse_args(tokens)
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
