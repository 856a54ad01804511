"""scantalk.atomic: a destination is either the old complete file / folder or the new one, never partial."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from scantalk.atomic import (
    atomic_dir,
    atomic_path,
    atomic_save_npy,
    atomic_write_bytes,
    atomic_write_text,
)


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_write_bytes_text_and_npy(tmp_path):
    assert atomic_write_bytes(tmp_path / "a.bin", b"\x00\x01") == tmp_path / "a.bin"
    assert (tmp_path / "a.bin").read_bytes() == b"\x00\x01"
    atomic_write_text(tmp_path / "a.txt", "é\r\nx", fsync=True)
    assert (tmp_path / "a.txt").read_bytes() == "é\r\nx".encode()  # newlines as given, UTF-8
    atomic_save_npy(tmp_path / "a.npy", np.arange(6).reshape(2, 3))
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy", allow_pickle=False), np.arange(6).reshape(2, 3))
    assert _leftovers(tmp_path) == []


def test_replace_keeps_the_old_file_on_error(tmp_path):
    dest = tmp_path / "out.json"
    dest.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(dest) as tmp:
            tmp.write_text("half")
            raise RuntimeError("crash mid-write")
    assert dest.read_text() == "old"
    assert _leftovers(tmp_path) == []
    with atomic_path(dest, suffix=".json") as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".json" and tmp.name.startswith(".")
        tmp.write_text("new")
    assert dest.read_text() == "new"


def test_files_get_the_umask_permissions(tmp_path):
    old = os.umask(0o027)
    try:
        atomic_write_text(tmp_path / "p.txt", "x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "p.txt").stat().st_mode) == 0o640  # not mkstemp's 0o600


def test_atomic_dir_swaps_a_whole_folder(tmp_path):
    dest = tmp_path / "ckpt"
    with atomic_dir(dest) as tmp:
        (tmp / "a").write_text("1")
    assert (dest / "a").read_text() == "1"
    with pytest.raises(ValueError):
        with atomic_dir(dest) as tmp:
            (tmp / "b").write_text("2")
            raise ValueError("crash")
    assert sorted(p.name for p in dest.iterdir()) == ["a"]  # the old folder, untouched
    old = tmp_path / "ckpt.old"
    with atomic_dir(dest, old=old) as tmp:
        (tmp / "c").write_text("3")
    assert sorted(p.name for p in dest.iterdir()) == ["c"] and not old.exists()
    assert _leftovers(tmp_path) == []


def test_atomic_dir_puts_the_old_folder_back_when_the_swap_fails(tmp_path, monkeypatch):
    dest = tmp_path / "out"
    dest.mkdir()
    (dest / "keep").write_text("old")
    real = os.replace
    calls = []

    def flaky(src, dst):
        calls.append((src, dst))
        if len(calls) == 2:  # the rename of the new folder into place
            raise OSError("disk full")
        return real(src, dst)

    monkeypatch.setattr(os, "replace", flaky)
    with pytest.raises(OSError):
        with atomic_dir(dest) as tmp:
            (tmp / "new").write_text("x")
    monkeypatch.setattr(os, "replace", real)
    assert (dest / "keep").read_text() == "old"
    assert _leftovers(tmp_path) == []
