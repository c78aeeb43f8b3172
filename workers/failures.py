"""How the worker tells a failure of the storage (retried after a pause) from one of the
panorama (recorded as its ``error``), and words for either (`workers.ingest`)."""

from __future__ import annotations

from app.core.db import is_storage_failure
from app.core.files import is_transient_os_error
from app.exceptions import (
    InvalidInputError,
    PanolocError,
    PayloadTooLargeError,
    StorageError,
    UnsupportedMediaError,
)

#: Errors that another attempt cannot fix (a `StorageError` only when not ``transient``).
PERMANENT_ERRORS = (UnsupportedMediaError, PayloadTooLargeError, InvalidInputError, StorageError)


def is_transient(exc: BaseException) -> bool:
    """A failure of the storage (files or database), not of the panorama (`workers.ingest`'s
    module docstring: the worker backs off and retries it)."""
    if isinstance(exc, StorageError):
        return exc.transient
    return is_transient_os_error(exc) or is_storage_failure(exc)


def describe_failure(exc: BaseException) -> str:
    """An error in words for the panorama's ``error`` and the log (a database error by its
    driver's message, without SQLAlchemy's statement and parameters)."""
    if isinstance(exc, PanolocError):
        return exc.message
    if is_storage_failure(exc):
        return f"the database refused the write: {getattr(exc, 'orig', None) or exc}"
    return f"{type(exc).__name__}: {exc}"
