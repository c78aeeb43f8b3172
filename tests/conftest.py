"""Shared database fixtures: every test that asks for ``db_settings`` / ``db_engine`` runs once
on SQLite (a file in ``tmp_path``) and once on the PostgreSQL at ``PANOLOC_TEST_POSTGRES_URL``
(default ``postgresql+psycopg://postgres@127.0.0.1:5432/test``).

On PostgreSQL each test gets its own schema (``search_path`` set in the URL, so subprocess
workers use it too), dropped afterwards: parallel runs never see each other's rows. Where no
PostgreSQL answers, those cases are skipped with the reason shown. Helpers live in
`tests/support/`.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator

import pytest
from sqlalchemy import Engine

from app.core.config import Settings
from app.core.db import make_engine, run_migrations
from tests.support import (
    insert_panorama,
    make_test_settings,
    postgres_schema_url,
    postgres_unreachable_reason,
)
from tests.support.fixtures import live_server  # noqa: F401  (a fixture, for every test)
from tests.support.images import encode, textured_rgb
from tests.support.milvus import release_milvus_lite_servers


@pytest.fixture(autouse=True)
def _root_logger_restored() -> Iterator[None]:
    """A test that configures logging (`app.cli.main`, `workers.cli.main`: `configure_logging`
    adds a handler on the root logger) leaves the root logger as it found it. The handler it
    added writes to that test's captured stderr, closed when the test ends: anything logged
    later (milvus-lite's exit hook, for one) would print a "Logging error" traceback."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for handler in root.handlers[:]:
        # pytest's own capture handlers come and go with each phase of a test: not ours.
        if handler not in handlers and not type(handler).__module__.startswith("_pytest"):
            root.removeHandler(handler)
            handler.close()
    root.setLevel(level)


@pytest.fixture(autouse=True)
def _milvus_lite_released() -> Iterator[None]:
    """The milvus-lite servers a test started are stopped at its end, not at the interpreter's
    exit (`tests.support.milvus.release_milvus_lite_servers`: all of them, so no fixture may
    keep a milvus-lite file open beyond one test)."""
    yield
    release_milvus_lite_servers()


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)])
def db_url(request, tmp_path) -> Iterator[str | None]:
    """The database URL of one backend, empty and private to this test (None = SQLite in
    ``tmp_path``)."""
    if request.param == "sqlite":
        yield None
        return
    reason = postgres_unreachable_reason()
    if reason:
        pytest.skip(reason)
    with postgres_schema_url() as url:
        yield url


@pytest.fixture
def db_settings(db_url, tmp_path) -> Settings:
    """Test settings (tiny backbone) on a migrated database of the current backend."""
    settings = make_test_settings(tmp_path / "data", db_url)
    engine = make_engine(settings)
    try:
        run_migrations(settings, engine)
    finally:
        engine.dispose()
    return settings


@pytest.fixture
def db_engine(db_settings) -> Iterator[Engine]:
    engine = make_engine(db_settings)
    yield engine
    engine.dispose()


@pytest.fixture
def queue_panorama(db_settings, db_engine):
    """``queue_panorama(seed, lat=0, lon=0) -> id``: a synthetic 128 x 64 panorama (PNG),
    stored and queued."""

    def _queue(seed: int, lat: float = 0.0, lon: float = 0.0) -> int:
        image = encode(textured_rgb(128, 64, seed), "PNG")
        return insert_panorama(db_settings, db_engine, image, lat, lon)

    return _queue
