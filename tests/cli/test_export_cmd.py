"""`scantalk export`: re-export a saved .npz animation (parser built in isolation)."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from scantalk.cli import export_cmd
from scantalk.errors import ExportError
from scantalk.export import write_animation
from scantalk.export.pointcache import read_mdd
from tests.support.animations import make_animation, talking_sphere


def parse(argv):
    parser = argparse.ArgumentParser()
    export_cmd.add_parser(parser.add_subparsers())
    return parser.parse_args(argv)


def test_npz_to_mdd_and_glb(tmp_path, capsys):
    v, f = talking_sphere(6)
    write_animation(tmp_path / "a.npz", make_animation(v, f, 30))
    assert export_cmd.run(parse(["export", str(tmp_path / "a.npz"), "-o",
                                 str(tmp_path / "a.mdd"), "--fps", "25"])) == 0
    cache = read_mdd(tmp_path / "a.mdd")
    np.testing.assert_array_equal(cache.vertices, v)
    assert cache.fps == pytest.approx(25, rel=1e-4)
    assert export_cmd.run(parse(["export", str(tmp_path / "a.npz"), "-o",
                                 str(tmp_path / "a.glb"), "--json", "--max-error", "1e-6"])) == 0
    out = capsys.readouterr().out
    summary = json.loads(out[out.index("{"):])
    assert summary["format"] == "glb" and summary["max_error"] <= 1e-6


def test_existing_output_is_refused(tmp_path):
    v, f = talking_sphere(2)
    write_animation(tmp_path / "a.npz", make_animation(v, f, 30))
    (tmp_path / "b.pc2").write_bytes(b"x")
    with pytest.raises(ExportError, match="--overwrite"):
        export_cmd.run(parse(["export", str(tmp_path / "a.npz"), "-o", str(tmp_path / "b.pc2")]))
    assert export_cmd.run(parse(["export", str(tmp_path / "a.npz"), "-o",
                                 str(tmp_path / "b.pc2"), "--overwrite"])) == 0
