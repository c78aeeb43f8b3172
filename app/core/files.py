"""Atomic file writes: write a temporary file, fsync it, rename it onto the target.

A reader never sees a half-written file: it sees the old one or the new one. A crash leaves
at most a ``.<name>.<random>.part`` file in the temporary folder, which the writer's owner may
sweep (the index snapshot does, `app.index.snapshot.remove_stale_part_files`).

This module imports nothing but the standard library, so every layer may use it, the pure
vision core (`app.vision.whitening`) included. Errors are the plain ``OSError`` of the failing
call; each caller turns it into its own `StorageError` message.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

_CHUNK_BYTES = 1 << 20

#: ``errno`` values that say the STORAGE failed, not the data written: out of space or quota,
#: a read-only or unreachable mount, permissions, too many open files, an I/O error. The same
#: write can succeed later (space freed, the volume remounted), so callers retry it.
#: Others (e.g. EEXIST / ENOTDIR: a file where a folder should be) are left to the caller.
TRANSIENT_ERRNOS = frozenset(
    getattr(errno, name)
    for name in ("ENOSPC", "EDQUOT", "EROFS", "EACCES", "EPERM", "EIO", "EAGAIN", "EBUSY",
                 "EINTR", "ENOMEM", "EMFILE", "ENFILE", "ETIMEDOUT", "ESTALE", "ENOLCK")
    if hasattr(errno, name)
)


def is_transient_os_error(exc: BaseException) -> bool:
    """True for an ``OSError`` whose errno is in `TRANSIENT_ERRNOS`."""
    return isinstance(exc, OSError) and exc.errno in TRANSIENT_ERRNOS


@contextlib.contextmanager
def atomic_write(
    path: str | os.PathLike, tmp_dir: str | os.PathLike | None = None
) -> Iterator[BinaryIO]:
    """Yield a binary file open for writing; when the block ends normally, flush and fsync
    it and ``os.replace`` it onto ``path``.

    ``tmp_dir``: where the temporary file is made (default: ``path``'s folder); it must be on
    the same filesystem as ``path`` for the rename to be atomic. Both folders are created.
    On any exception (in the block or while writing) the temporary file is removed and the
    exception propagates; ``path`` is left as it was.
    """
    path = Path(path)
    tmp_dir = path.parent if tmp_dir is None else Path(tmp_dir)
    tmp_dir.mkdir(parents=True, exist_ok=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=tmp_dir, prefix=f".{path.name}.", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp_name)
        raise


def atomic_write_bytes(
    path: str | os.PathLike, data: bytes, tmp_dir: str | os.PathLike | None = None
) -> None:
    """Write ``data`` to ``path`` atomically (`atomic_write`)."""
    with atomic_write(path, tmp_dir) as fh:
        fh.write(data)


def fsync_file(path: str | os.PathLike) -> None:
    """Flush a file that is already written to the disk (before renaming it into place)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def sha256_file(path: str | os.PathLike) -> str:
    """The hex SHA-256 of a file's bytes, read in 1 MiB chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(_CHUNK_BYTES):
            digest.update(chunk)
    return digest.hexdigest()
