"""The atomic write-then-rename helper."""

from __future__ import annotations

import os

import pytest

from app.core.files import atomic_write, atomic_write_bytes, sha256_file


def test_atomic_write_replaces_the_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "sub" / "f.bin"
    atomic_write_bytes(path, b"old")
    with atomic_write(path) as fh:
        fh.write(b"new")
        assert path.read_bytes() == b"old"  # readers see the old file until the rename
    assert path.read_bytes() == b"new"
    assert os.listdir(path.parent) == ["f.bin"]
    assert sha256_file(path) == "11507a0e2f5e69d5dfa40a62a1bd7b6ee57e6bcd85c67c9b8431b36fff21c437"


def test_atomic_write_through_another_folder(tmp_path):
    path, tmp_dir = tmp_path / "final" / "f.bin", tmp_path / "tmp"
    with atomic_write(path, tmp_dir) as fh:
        fh.write(b"data")
        (tmp,) = tmp_dir.iterdir()  # the temporary file, named after the target
        assert tmp.name.startswith(".f.bin.") and tmp.name.endswith(".part")
    assert path.read_bytes() == b"data" and list(tmp_dir.iterdir()) == []


def test_an_error_while_writing_keeps_the_old_file_and_removes_the_temporary(tmp_path):
    path = tmp_path / "f.bin"
    atomic_write_bytes(path, b"old")
    with pytest.raises(OSError, match="disk full"), atomic_write(path) as fh:
        fh.write(b"half")
        raise OSError(28, "disk full")
    assert path.read_bytes() == b"old" and os.listdir(tmp_path) == ["f.bin"]
