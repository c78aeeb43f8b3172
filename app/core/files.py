"""Atomic file writes: write a temporary file, fsync it, rename it over the target.

A reader sees the old file or the new one, never a partial one, even if the writer is killed
mid-write (``os.replace`` is atomic when both names are on one file system).
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO


@contextmanager
def atomic_write(path: Path, tmp_dir: Path | None = None) -> Iterator[IO[bytes]]:
    """A binary file to write that replaces ``path`` when the block ends without an error.

    The temporary file lies in ``tmp_dir`` (default ``path.parent``; it must be on the same
    file system) and is removed if the block raises.
    """
    path = Path(path)
    # A fresh name opened with "x" (not mkstemp): the file gets the usual umask permissions.
    tmp = Path(tmp_dir or path.parent) / f".{path.name}.{uuid.uuid4().hex[:12]}.tmp"
    try:
        with open(tmp, "xb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: Path, data: bytes, tmp_dir: Path | None = None) -> None:
    """Replace ``path`` by ``data`` atomically (see `atomic_write`)."""
    with atomic_write(path, tmp_dir) as f:
        f.write(data)
