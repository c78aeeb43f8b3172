"""Original uploads, content addressed: ``<data_dir>/images/<sha256[:2]>/<sha256>.<ext>``
(the same bytes are stored once).

An upload is copied to ``<data_dir>/tmp`` while it is hashed (or staged there by the API) and
renamed into place (`ImageStore.adopt`), so a reader never sees a half-written image; an
``OSError`` (disk full, read-only directory) becomes a `StorageError` that says what failed.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import tempfile
from pathlib import Path
from typing import IO

from app.core.files import fsync_file, is_transient_os_error
from app.exceptions import StorageError

_CHUNK_BYTES = 1 << 20


class ImageStore:
    """Original uploads, content addressed by SHA-256."""

    def __init__(self, data_dir: Path | str):
        self.data_dir = Path(data_dir)
        self.images_dir = self.data_dir / "images"  # as `Settings.images_dir`
        self.tmp_dir = self.data_dir / "tmp"  # as `Settings.uploads_tmp_dir`: same file system

    @staticmethod
    def relative_path(sha256: str, ext: str) -> str:
        ext = ext.lower().lstrip(".")
        return f"images/{sha256[:2]}/{sha256}.{ext}"

    def save_stream(self, source: IO[bytes] | bytes | str | os.PathLike, ext: str) -> tuple[str, str]:
        """Store a file object, bytes or a file path; returns ``(sha256, relative_path)``.

        The bytes are hashed while they are copied to ``tmp_dir``, then the copy is
        `adopt`-ed (dropped if the same content is already stored).
        """
        if isinstance(source, (str, os.PathLike)):
            with open(source, "rb") as fh:
                return self.save_stream(fh, ext)
        if isinstance(source, (bytes, bytearray, memoryview)):
            source = io.BytesIO(bytes(source))
        digest = hashlib.sha256()
        try:
            self.tmp_dir.mkdir(parents=True, exist_ok=True)
            fd, tmp_name = tempfile.mkstemp(dir=self.tmp_dir, prefix=".", suffix=".upload")
        except OSError as exc:
            raise self._error(exc) from exc
        try:
            with os.fdopen(fd, "wb") as out:
                while chunk := source.read(_CHUNK_BYTES):
                    digest.update(chunk)
                    out.write(chunk)
        except BaseException as exc:
            with contextlib.suppress(OSError):
                os.unlink(tmp_name)
            if isinstance(exc, OSError):
                raise self._error(exc) from exc
            raise
        sha256 = digest.hexdigest()
        return sha256, self.adopt(Path(tmp_name), sha256, ext)

    def adopt(self, staged_path: Path, sha256: str, ext: str) -> str:
        """Rename a complete file from ``tmp_dir`` (the data directory's filesystem) into
        place, no copy; returns its path relative to ``data_dir``. ``sha256`` is its hash, as
        the caller computed it while writing it (not read again). The staged file is consumed:
        renamed, or deleted when the same content is stored already (that file is kept) or
        when storing fails (`StorageError`)."""
        relative = self.relative_path(sha256, ext)
        final_path = self.data_dir / relative
        adopted = False
        try:
            if not final_path.exists():
                final_path.parent.mkdir(parents=True, exist_ok=True)
                fsync_file(staged_path)  # on disk before it gets its permanent name
                os.replace(staged_path, final_path)
                adopted = True
            else:
                # The same bytes are stored already (perhaps left by a deleted panorama):
                # made young again, so the reconcile (`app.services.reconcile`), which spares
                # files younger than its grace period, cannot remove it before our row exists.
                with contextlib.suppress(OSError):
                    os.utime(final_path)
            return relative
        except OSError as exc:
            raise self._error(exc) from exc
        finally:
            if not adopted:
                with contextlib.suppress(OSError):
                    Path(staged_path).unlink()

    def _error(self, exc: OSError) -> StorageError:
        return StorageError(
            f"could not store the image in {self.images_dir}: {exc.strerror or exc} "
            f"(check free disk space and that PANOLOC_DATA_DIR={self.data_dir} is writable)",
            transient=is_transient_os_error(exc),
        )

    def path(self, relative: str) -> Path:
        """Absolute path of a stored image (``relative`` as saved in ``Panorama.image_path``)."""
        path = (self.data_dir / relative).resolve()
        if not path.is_relative_to(self.data_dir.resolve()):
            raise StorageError(f"image path {relative!r} points outside the data directory")
        return path

    def read_bytes(self, relative: str) -> bytes:
        return self.path(relative).read_bytes()

    def delete(self, relative: str) -> None:
        """Remove a stored image; a missing file is not an error."""
        with contextlib.suppress(FileNotFoundError):
            self.path(relative).unlink()
