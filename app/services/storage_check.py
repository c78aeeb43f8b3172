"""Can the data directory be written? The readiness probe's storage check.

Every write of the service (uploads, descriptors, the index snapshot) starts in
``<data_dir>/tmp`` (`app.core.files.atomic_write`), so the check writes and removes a small
file there, and asks the filesystem for free space: an upload needs room, and a full disk
may still accept a file of a few bytes. Cheap, and cached for `CACHE_S` per directory, so a
probe polled every second costs one write every two seconds at most.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

#: How long a result is reused (seconds).
CACHE_S = 2.0
#: The probe file's size: a block, so that a full disk refuses it.
PROBE_BYTES = 4096

_lock = threading.Lock()
_cache: dict[Path, tuple[float, str]] = {}


def _probe(tmp_dir: Path) -> str:
    try:
        tmp_dir.mkdir(exist_ok=True)  # as uploads do; never a missing data directory
        path = tmp_dir / f".storage-check-{os.getpid()}-{threading.get_ident()}"
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.write(fd, b"\0" * PROBE_BYTES)
        finally:
            os.close(fd)
            path.unlink(missing_ok=True)
        stat = os.statvfs(tmp_dir)
    except OSError as exc:
        return f"storage not writable: {exc.strerror or exc} ({tmp_dir})"
    if stat.f_bavail * stat.f_frsize < PROBE_BYTES:
        return f"storage not writable: no free space left ({tmp_dir})"
    return "ok"


def storage_status(tmp_dir: Path, cache_s: float | None = None) -> str:
    """``"ok"``, or ``"storage not writable: <why>"`` for the directory where writes start
    (``Settings.uploads_tmp_dir``); cached for ``cache_s`` seconds (default `CACHE_S`)."""
    key = Path(tmp_dir)
    cache_s = CACHE_S if cache_s is None else cache_s
    now = time.monotonic()
    with _lock:
        cached = _cache.get(key)
        if cached is not None and now - cached[0] < cache_s:
            return cached[1]
    status = _probe(key)
    with _lock:
        _cache[key] = (time.monotonic(), status)
    return status
