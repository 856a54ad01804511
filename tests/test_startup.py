"""Start-up: `import scantalk` and `scantalk --help` must not import torch (or numpy / transformers)."""

from __future__ import annotations

import subprocess
import sys

from scantalk import cli

HEAVY = ("torch", "transformers", "numpy", "scipy")


def _modules_after(code: str) -> list[str]:
    probe = f"{code}\nimport sys\nprint('loaded:' + ','.join(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    line = out.stdout.strip().splitlines()[-1]
    assert line.startswith("loaded:"), out.stdout
    return [m for m in line[len("loaded:"):].split(",") if m]


def test_import_scantalk_imports_no_heavy_library():
    assert _modules_after("import scantalk; scantalk.__version__") == []


def test_help_imports_no_heavy_library():
    code = ("import contextlib, io\nfrom scantalk.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    try:\n        main(['--help'])\n    except SystemExit:\n        pass")
    assert _modules_after(code) == []


def test_stream_help_imports_no_torch():
    code = ("import contextlib, io\nfrom scantalk.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    try:\n        main(['stream', '--help'])\n    except SystemExit:\n        pass")
    assert "torch" not in _modules_after(code)


def test_summaries_match_each_command_help():
    """`scantalk --help` lists the same one-line help as each command registers."""
    import argparse

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {choice.dest: choice.help for choice in sub._choices_actions}
    assert helps == cli.SUMMARIES
    assert set(cli.SUMMARIES) == set(cli.COMMANDS)
