"""Fuzzing the readers: corrupted files give a valid Mesh or a MeshError, never another exception.

Files are corrupted in many ways (truncation at random offsets, flipped bytes, deleted lines,
inserted garbage, NaN/inf/huge numbers, huge indices and counts). Generated meshes in every
format are always fuzzed; real meshes from ../shared are fuzzed too when it is present.
Whatever is read must also survive ``repair_mesh`` and ``inspect_mesh`` (result or MeshError).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from scantalk.errors import MeshError
from scantalk.geometry import Mesh, read_mesh, write_mesh
from scantalk.geometry.inspect import inspect_mesh
from scantalk.geometry.repair import repair_mesh
from tests.support.meshes import icosphere
from tests.support.shared import SHARED

_NUM = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def _mutations(data: bytes, rng: np.random.Generator, n: int) -> list[tuple[str, bytes]]:
    out: list[tuple[str, bytes]] = []
    size = len(data)
    kinds = ["truncate", "flip", "delete_line", "garbage", "nan", "huge_number", "huge_index", "swap_lines",
             "zero_block", "duplicate_block"]
    for i in range(n):
        kind = kinds[i % len(kinds)]
        d = bytearray(data)
        if kind == "truncate":
            d = d[: int(rng.integers(0, size))]
        elif kind == "flip":
            for pos in rng.integers(0, size, size=int(rng.integers(1, 20))):
                d[pos] = int(rng.integers(0, 256))
        elif kind == "delete_line":
            lines = bytes(d).split(b"\n")
            for _ in range(int(rng.integers(1, 4))):
                if len(lines) > 1:
                    del lines[int(rng.integers(0, len(lines)))]
            d = bytearray(b"\n".join(lines))
        elif kind == "garbage":
            pos = int(rng.integers(0, size))
            d[pos:pos] = rng.integers(0, 256, size=int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
        elif kind in ("nan", "huge_number", "huge_index"):
            matches = list(_NUM.finditer(bytes(d)))
            if matches:
                m = matches[int(rng.integers(0, len(matches)))]
                repl = {"nan": [b"nan", b"inf", b"-inf", b"1e999"],
                        "huge_number": [b"1e308", b"-99999999999999999999", b"3.4e38"],
                        "huge_index": [b"2147483647", b"99999999999", b"-7", b"0"]}[kind]
                d[m.start():m.end()] = repl[int(rng.integers(0, len(repl)))]
            else:
                d[int(rng.integers(0, size)):] = b"\xff\xff\xff\x7f"
        elif kind == "swap_lines":
            lines = bytes(d).split(b"\n")
            if len(lines) > 2:
                a, b = rng.integers(0, len(lines), size=2)
                lines[a], lines[b] = lines[b], lines[a]
            d = bytearray(b"\n".join(lines))
        elif kind == "zero_block":
            pos = int(rng.integers(0, size))
            d[pos:pos + 64] = b"\x00" * len(d[pos:pos + 64])
        elif kind == "duplicate_block":
            pos = int(rng.integers(0, size))
            d[pos:pos] = d[pos:pos + int(rng.integers(1, 200))]
        out.append((kind, bytes(d)))
    return out


def _check(path: Path, *, deep: bool) -> str:
    try:
        mesh = read_mesh(path)
    except MeshError as exc:
        assert str(path) in str(exc), f"error does not name the file: {exc}"
        return "error"
    assert isinstance(mesh, Mesh)
    assert np.isfinite(mesh.vertices).all()
    if mesh.faces is not None:
        assert mesh.faces.min() >= 0 and mesh.faces.max() < mesh.num_vertices
    if deep:
        try:
            res = repair_mesh(mesh)
            assert res.input_to_repaired.shape == (mesh.num_vertices,)
        except MeshError:
            pass
        info = inspect_mesh(mesh)
        assert info["vertices"] == mesh.num_vertices
    return "mesh"


def _generated(tmp_path: Path) -> list[Path]:
    v, f = icosphere(1, 0.1)
    mesh = Mesh(v, f)
    paths = []
    for name, ascii in (("g.obj", False), ("g.ply", False), ("ga.ply", True), ("g.off", False),
                        ("g.stl", False), ("ga.stl", True), ("g.xyz", False)):
        p = tmp_path / name
        write_mesh(p, mesh, ascii=ascii)
        paths.append(p)
    # a big-endian PLY with quads, written by hand
    quad = (b"ply\nformat binary_big_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
            b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
            + np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], ">f4").tobytes()
            + b"\x04" + np.array([0, 1, 2, 3], ">i4").tobytes())
    (tmp_path / "q.ply").write_bytes(quad)
    paths.append(tmp_path / "q.ply")
    return paths


def test_fuzz_generated_meshes(tmp_path):
    rng = np.random.default_rng(1234)
    outcomes = {"mesh": 0, "error": 0}
    for base in _generated(tmp_path):
        data = base.read_bytes()
        assert _check(base, deep=False) == "mesh"
        for i, (kind, blob) in enumerate(_mutations(data, rng, 40)):
            p = tmp_path / f"fz_{i}_{kind}{base.suffix}"
            p.write_bytes(blob)
            outcomes[_check(p, deep=i % 4 == 0)] += 1
            p.unlink()
    # both outcomes happen: the fuzzer really corrupts, and some corruptions stay readable
    assert outcomes["error"] > 50 and outcomes["mesh"] > 20, outcomes


_REAL = [
    "data/meshes/flame/FLAME_sample.ply",
    "data/meshes/vocaset_templates/FaceTalk_170725_00137_TA.ply",
    "data/meshes/other_topologies/sfm_reference_845.obj",
    "data/meshes/other_topologies/mediapipe_canonical_face.obj",
]


@pytest.mark.shared
@pytest.mark.parametrize("relative", _REAL)
def test_fuzz_real_meshes(tmp_path, relative):
    src = SHARED / relative
    if not src.exists():
        pytest.skip(f"needs ../shared/{relative}")
    rng = np.random.default_rng(abs(hash(relative)) % 2**32)
    data = src.read_bytes()
    outcomes = {"mesh": 0, "error": 0}
    for i, (kind, blob) in enumerate(_mutations(data, rng, 30)):
        p = tmp_path / f"fz_{i}_{kind}{src.suffix}"
        p.write_bytes(blob)
        outcomes[_check(p, deep=False)] += 1
    assert outcomes["error"] > 0, outcomes


def test_fuzz_ply_header_counts(tmp_path):
    """Huge or negative element counts must not allocate or loop for ever."""
    v, f = icosphere(1, 0.1)
    base = tmp_path / "b.ply"
    write_mesh(base, Mesh(v, f))
    data = base.read_bytes()
    for count in (b"999999999999", b"2147483647", b"-1", b"0", b"x"):
        for element in (b"vertex", b"face"):
            blob = re.sub(rb"element " + element + rb" \d+", b"element " + element + b" " + count, data)
            p = tmp_path / f"c_{element.decode()}_{count.decode()}.ply"
            p.write_bytes(blob)
            assert _check(p, deep=False) in ("mesh", "error")
