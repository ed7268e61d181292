"""Atomic writes: nothing half-written, usual file modes."""

import os
import stat

import pytest

from facefactor._atomic import PARTIAL_MARKER, atomic_dir, atomic_path


def test_atomic_path_success_and_mode(tmp_path):
    target = tmp_path / "a.txt"
    with atomic_path(target) as tmp:
        tmp.write_text("new")
        assert not target.exists()
    assert target.read_text() == "new"
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~mask


def test_atomic_path_failure_keeps_old_content(tmp_path):
    target = tmp_path / "a.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_atomic_dir_marker_and_failure(tmp_path):
    target = tmp_path / "store"
    with pytest.raises(ValueError):
        with atomic_dir(target) as tmp:
            assert (tmp / PARTIAL_MARKER).exists()
            raise ValueError("bad input")
    assert not target.exists() and list(tmp_path.iterdir()) == []
    with atomic_dir(target) as tmp:
        (tmp / "x").write_text("1")
    assert (target / "x").read_text() == "1" and not (target / PARTIAL_MARKER).exists()
    with pytest.raises(FileExistsError, match="already exists"):
        with atomic_dir(target):
            pass
