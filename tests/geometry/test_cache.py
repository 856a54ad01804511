"""The content-addressed operator cache: keys, hits, corruption, concurrency, location."""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from pathlib import Path

import numpy as np
import pytest

from scantalk.geometry import cache as cache_mod
from scantalk.geometry.cache import (
    FORMAT_VERSION,
    OperatorCache,
    get_operators,
    operator_key,
)
from tests.support.meshes import icosphere


@pytest.fixture
def mesh() -> tuple[np.ndarray, np.ndarray]:
    v, f = icosphere(2, 0.1)  # 162 vertices: fast dense eigen-solve
    return v.astype(np.float32).astype(np.float64), f  # float32-representable


def _entries(d: Path) -> list[Path]:
    return sorted(d.glob("*.npz"))


def _same(a, b) -> None:
    for name in ("mass", "evals", "evecs", "frames"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    for name in ("laplacian", "grad_x", "grad_y"):
        assert (getattr(a, name) != getattr(b, name)).nnz == 0
    assert (a.method, a.eps_mode, a.k_eig) == (b.method, b.eps_mode, b.k_eig)


def test_miss_then_hit(tmp_path, mesh):
    v, f = mesh
    a = get_operators(v, f, 16, cache_dir=tmp_path)
    assert "cache" not in a.report
    assert len(_entries(tmp_path)) == 1
    b = get_operators(v, f, 16, cache_dir=tmp_path)
    assert b.report["cache"]["hit"] is True
    _same(a, b)
    # different k, method or eps_mode: different entries
    get_operators(v, f, 8, cache_dir=tmp_path)
    get_operators(v, f, 16, method="robust", cache_dir=tmp_path)
    get_operators(v, f, 16, eps_mode="relative", cache_dir=tmp_path)
    assert len(_entries(tmp_path)) == 4


def test_float32_float64_fortran_and_strided_inputs_share_one_entry(tmp_path, mesh):
    v, f = mesh
    variants = [
        (v.astype(np.float32), f.astype(np.int32)),
        (np.asfortranarray(v), np.asfortranarray(f)),
        (np.repeat(v, 2, axis=1)[:, ::2], f),  # non-contiguous view
        (v.astype(">f8"), f.astype(">i8")),  # big-endian
        (v.tolist(), f.tolist()),
    ]
    key = operator_key(v, f, 16)
    for vv, ff in variants:
        assert operator_key(vv, ff, 16) == key
    first = get_operators(v, f, 16, cache_dir=tmp_path)
    for vv, ff in variants:
        hit = get_operators(vv, ff, 16, cache_dir=tmp_path)
        assert hit.report["cache"]["hit"] is True
        _same(first, hit)
    assert len(_entries(tmp_path)) == 1
    # a genuinely different mesh (not float32-representable) does not collide
    assert operator_key(v + 1e-12, f, 16) != key


def test_key_depends_on_everything():
    v, f = icosphere(1, 1.0)
    k = operator_key(v, f, 16)
    assert operator_key(v, f, 17) != k
    assert operator_key(v, f, 16, method="robust") != k
    assert operator_key(v, f, 16, eps_mode="relative") != k
    assert operator_key(v, f[:, [1, 2, 0]], 16) != k
    assert operator_key(v, None, 16) != k
    assert isinstance(FORMAT_VERSION, int)


@pytest.mark.parametrize("damage", ["truncate", "flip", "empty", "garbage"])
def test_corrupted_entries_are_detected_and_recomputed(tmp_path, mesh, damage):
    v, f = mesh
    good = get_operators(v, f, 16, cache_dir=tmp_path)
    (path,) = _entries(tmp_path)
    raw = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(raw[: len(raw) // 2])
    elif damage == "flip":
        buf = bytearray(raw)
        i = len(buf) // 3
        buf[i] ^= 0xFF
        path.write_bytes(bytes(buf))
    elif damage == "empty":
        path.write_bytes(b"")
    else:
        path.write_bytes(b"PK\x03\x04 not really a zip file")
    again = get_operators(v, f, 16, cache_dir=tmp_path)
    assert "cache" not in again.report  # recomputed, not read
    _same(good, again)
    # and the entry was rewritten valid
    third = get_operators(v, f, 16, cache_dir=tmp_path)
    assert third.report["cache"]["hit"] is True


def test_flip_inside_the_arrays_is_caught_by_the_checksum(tmp_path, mesh):
    """Rewrite an entry with one changed value but a valid zip: the stored checksum rejects it."""
    v, f = mesh
    get_operators(v, f, 16, cache_dir=tmp_path)
    (path,) = _entries(tmp_path)
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    data["evals"] = data["evals"].copy()
    data["evals"][3] *= 1.0000001
    np.savez(path, **data)
    c = OperatorCache(tmp_path)
    assert c.load(operator_key(v, f, 16)) is None
    assert not path.exists()  # invalid entries are removed


def test_entries_are_pickle_free(tmp_path, mesh):
    v, f = mesh
    get_operators(v, f, 16, cache_dir=tmp_path)
    (path,) = _entries(tmp_path)
    with np.load(path, allow_pickle=False) as z:
        for name in z.files:
            assert z[name].dtype != object


def _worker(args: tuple[str, int]) -> tuple[int, float]:
    directory, seed = args
    v, f = icosphere(3, 0.1)
    ops = get_operators(v, f, 24, cache_dir=directory)
    return int(ops.k_eig), float(ops.evals[5])


def _store_worker(args: tuple[str, int]) -> bool:
    directory, n = args
    v, f = icosphere(2, 0.1)
    from scantalk.geometry.operators import compute_operators

    ops = compute_operators(v, f, 8)
    c = OperatorCache(directory)
    key = operator_key(v, f, 8)
    for _ in range(n):
        c.store(key, ops)  # no lock: only atomic replaces
        assert c.load(key) is not None
    return True


def test_concurrent_processes_on_the_same_key(tmp_path):
    ctx = mp.get_context("spawn")
    with ctx.Pool(2) as pool:
        results = pool.map(_worker, [(str(tmp_path), 0), (str(tmp_path), 1)])
        # raw concurrent writers, no lock: every read in between sees a complete entry
        raw_ok = pool.map(_store_worker, [(str(tmp_path / "raw"), 15)] * 2)
    assert results[0] == results[1]
    assert len(_entries(tmp_path)) == 1
    v, f = icosphere(3, 0.1)
    hit = OperatorCache(tmp_path).load(operator_key(v, f, 24))
    assert hit is not None and hit.k_eig == 24
    assert not list(tmp_path.glob("*.tmp"))
    assert all(raw_ok)
    assert len(_entries(tmp_path / "raw")) == 1
    assert not list((tmp_path / "raw").glob("*.tmp"))


def test_location_env_var_and_default(tmp_path, monkeypatch, mesh):
    v, f = mesh
    monkeypatch.setenv("SCANTALK_CACHE_DIR", str(tmp_path / "env"))
    assert OperatorCache().directory == tmp_path / "env"
    get_operators(v, f, 8)
    assert len(_entries(tmp_path / "env")) == 1
    monkeypatch.delenv("SCANTALK_CACHE_DIR")
    d = cache_mod.default_cache_dir()
    assert d.name == "operators" and "scantalk" in str(d)


def test_put_path_for_and_clear(tmp_path, mesh):
    v, f = mesh
    from scantalk.geometry.operators import compute_operators

    c = OperatorCache(tmp_path)
    ops = compute_operators(v, f, 8)
    p = c.put(v, f, ops)
    assert p == c.path_for(operator_key(v, f, 8)) and p.is_file()
    _same(c.get(v, f, 8), ops)
    assert c.clear() == 1
    assert not _entries(tmp_path)
    assert OperatorCache(tmp_path / "missing").clear() == 0


def test_unwritable_cache_still_returns_operators(tmp_path, mesh, monkeypatch):
    v, f = mesh

    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(OperatorCache, "store", fail)
    ops = get_operators(v, f, 8, cache_dir=tmp_path)
    assert "could not write" in ops.report["cache"]["error"]
    assert np.all(np.isfinite(ops.evecs))


@pytest.mark.shared
def test_flame_cache_hit_time(tmp_path, shared_file, record_property, capsys):
    with np.load(shared_file("parity/operators_FLAME_sample.npz")) as z:
        v, f = z["verts"], z["faces"]
    get_operators(v, f, 128, cache_dir=tmp_path)
    times = []
    for _ in range(5):
        t = time.perf_counter()
        ops = get_operators(v, f, 128, cache_dir=tmp_path)
        times.append(time.perf_counter() - t)
    assert ops.report["cache"]["hit"] is True
    best = min(times)
    record_property("flame_cache_hit_s", best)
    with capsys.disabled():
        print(f"\n[cache] FLAME_sample hit: best {best * 1e3:.1f} ms, median {sorted(times)[2] * 1e3:.1f} ms")
    assert os.path.getsize(ops.report["cache"]["path"]) > 0
