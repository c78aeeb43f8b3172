"""Uploaded files are spooled into the service's own directory, never the system temp dir.

Starlette's form parser keeps each uploaded file in a ``SpooledTemporaryFile``: in memory up to
1 MB, then in a temporary file made in the system temp dir (``/tmp``), a disk the service does
not watch: when it was full, an upload or a query answered a misleading 400 "There was an
error parsing the body", ``/readyz`` said ready and nothing was logged. Here:

- `SpoolFile` replaces the parser's ``SpooledTemporaryFile`` (`install`, once per process): its
  temporary file is made in the directory of the request being parsed, ``spool_dir_var``,
  which `SpoolDirMiddleware` sets from ``Settings.spool_dir`` (``PANOLOC_UPLOAD_SPOOL_DIR``,
  default ``<data_dir>/tmp``; outside a request: the system default, as before);
- a write that fails there (disk full, read-only, quota) raises a transient `StorageError`
  that names the setting (the absolute path goes to the log only); FastAPI wraps any error
  met while reading a form into a 400 whose cause is that error, and `app.api.errors` answers
  such a 400 as its cause: 503 with the reason.

``/readyz`` checks the spool directory when it is not the data directory's ``tmp/`` (which its
``storage`` check probes already).
"""

from __future__ import annotations

import contextvars
import logging
import tempfile
from pathlib import Path

from starlette import formparsers
from starlette.types import ASGIApp, Receive, Scope, Send

from app.core.files import is_transient_os_error
from app.exceptions import StorageError

logger = logging.getLogger(__name__)

#: The spool directory of the request being parsed (None: the system temp dir).
spool_dir_var: contextvars.ContextVar[Path | None] = contextvars.ContextVar(
    "panoloc_spool_dir", default=None
)


def _spool_error(exc: OSError, spool_dir: Path | None) -> StorageError:
    logger.warning("cannot spool an upload in %s: %s", spool_dir or tempfile.gettempdir(), exc)
    return StorageError(
        f"the upload could not be spooled to disk: {exc.strerror or exc}; free space in the "
        "upload spool directory (PANOLOC_UPLOAD_SPOOL_DIR, default PANOLOC_DATA_DIR/tmp) "
        "and retry",
        transient=is_transient_os_error(exc) or isinstance(exc, FileNotFoundError),
    )


class SpoolFile(tempfile.SpooledTemporaryFile):
    """The form parser's spooled file, rolled over into ``spool_dir_var`` (module docstring);
    an ``OSError`` of the disk is a `StorageError`."""

    def __init__(self, max_size: int = 0, *args, **kwargs):
        self.spool_dir = spool_dir_var.get()
        kwargs.setdefault("dir", self.spool_dir)
        super().__init__(max_size, *args, **kwargs)

    def write(self, data):
        try:
            return super().write(data)
        except OSError as exc:
            raise _spool_error(exc, self.spool_dir) from exc

    def seek(self, *args):
        try:  # flushes what the buffer still holds: a full disk may first say so here
            return super().seek(*args)
        except OSError as exc:
            raise _spool_error(exc, self.spool_dir) from exc


def install() -> None:
    """Make Starlette's form parser spool with `SpoolFile` (idempotent)."""
    formparsers.SpooledTemporaryFile = SpoolFile  # type: ignore[misc]


class SpoolDirMiddleware:
    """Sets `spool_dir_var` to ``spool_dir`` for each HTTP request (pure ASGI)."""

    def __init__(self, app: ASGIApp, spool_dir: Path):
        install()
        self.app = app
        self.spool_dir = Path(spool_dir)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        token = spool_dir_var.set(self.spool_dir)
        try:
            await self.app(scope, receive, send)
        finally:
            spool_dir_var.reset(token)
