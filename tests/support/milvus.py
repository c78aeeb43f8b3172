"""A real Milvus standalone server for the tests, on 127.0.0.1.

The PyPI package ``milvus`` (2.3.x, "embedded Milvus", in the ``test`` extra on Linux x86-64)
ships the ``milvus`` binary of that release compressed inside the wheel; ``MilvusServer.start``
unpacks it into a base directory (~450 MB), runs ``milvus run standalone`` there (its own
embedded etcd, local object storage, nothing fetched: it starts with no network) and waits for
its health endpoint: ~10 s on this 2-core machine. It picks free ports from 19530 upwards when
19530 is taken. milvus-lite (a ``.db`` file) is single-process, so several API processes
sharing one index need this server (or a real deployment).

Client pairing (checked 2026-12-15): Milvus's release notes pair server 2.3.5 with pymilvus
2.3.5, pymilvus's own table pairs 2.3.x with 2.3.7, and the ``milvus`` package's ``client``
extra asks for ``pymilvus>=2.3.0b1,<2.4``; milvus-lite's ``.db`` URIs need pymilvus >= 2.4.
pymilvus 3.0.4 against this server was tried for create/insert/search (with a filter)/delete/
``count(*)``: all work. Its default consistency level (Bounded, ~5 s staleness) answered a search
right after an insert with nothing, and one right after a delete still with the deleted row;
``consistency_level="Strong"`` answered both right.
"""

from __future__ import annotations

import contextlib
import importlib.util
from collections.abc import Iterator
from pathlib import Path


def milvus_server_unavailable_reason() -> str | None:
    """None when a Milvus server can be started here and panoloc can use it, else why not
    (shown in the skip)."""
    from app.core.config import Settings

    if (importlib.util.find_spec("app.index.milvus.backend") is None
            or "index_uri" not in Settings.model_fields):
        return ("the Milvus index backend is not merged yet (no app.index.milvus.backend or "
                "Settings.index_uri / PANOLOC_INDEX_URI)")
    if importlib.util.find_spec("pymilvus") is None:
        return "pymilvus (the Milvus client) is not installed"
    if importlib.util.find_spec("milvus") is None:
        return ("the `milvus` package (embedded Milvus standalone server, test extra on "
                "Linux x86-64) is not installed")
    return None


@contextlib.contextmanager
def milvus_server(base_dir: Path) -> Iterator[int]:
    """A Milvus standalone server with its binary, config, logs and data under ``base_dir``,
    running while the context is open; yields its gRPC port on 127.0.0.1."""
    from milvus import MilvusServer

    server = MilvusServer()
    server.set_base_dir(str(base_dir))
    server.start()  # returns once the server's /healthz says OK (raises after 180 s)
    try:
        yield server.listen_port
    finally:
        server.stop()  # SIGTERM, SIGKILL after 1 s


def release_milvus_lite_servers() -> None:
    """Stop every milvus-lite server of this process (one per ``.db`` file: gRPC threads and
    the open file). milvus-lite keeps them until the interpreter exits and then stops them
    from an ``atexit`` hook that logs each stop; a test releases the ones it started instead.
    Nothing to do, and nothing imported, where milvus-lite was never used."""
    import sys

    manager = sys.modules.get("milvus_lite.server_manager")
    if manager is not None:
        manager.server_manager_instance.release_all()
