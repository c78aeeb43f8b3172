"""The database engine, transactions and migrations.

One engine per database URL per process (`get_engine`). Every write is one transaction, made
one of three ways: the API's services on the request's session (`app.api.deps.SessionDep`),
committing it themselves; the job queue (`app.jobs`) and the reconcile in ``engine.begin()``;
other code in `session_scope` (commit on success, rollback on error). The schema is made only
by Alembic (`run_migrations`), never by ``create_all``.

SQLite runs in WAL mode with a busy timeout so the API and several workers can share one file.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import threading
from collections.abc import Iterator
from pathlib import Path

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session

from app.core.config import Settings

logger = logging.getLogger(__name__)

#: ``migrations/`` at the repository root (holds ``env.py`` and ``versions/``).
MIGRATIONS_DIR = Path(__file__).resolve().parents[2] / "migrations"

_engines: dict[tuple[str, int], Engine] = {}
_engines_lock = threading.Lock()
# An arbitrary constant: the PostgreSQL advisory lock that serialises concurrent migrations.
_PG_MIGRATION_LOCK_ID = 7_246_011


def is_sqlite(engine: Engine) -> bool:
    return engine.dialect.name == "sqlite"


def make_engine(settings: Settings, **connect_args) -> Engine:
    """A new engine for ``settings.sqlalchemy_url``; extra ``connect_args`` go to the driver
    (tests use ``options=-csearch_path=...`` for a private PostgreSQL schema)."""
    url = make_url(settings.sqlalchemy_url)
    if url.get_backend_name() == "sqlite":
        if url.database and url.database != ":memory:":
            Path(url.database).parent.mkdir(parents=True, exist_ok=True)
        busy_timeout_ms = settings.sqlite_busy_timeout_ms
        engine = create_engine(
            url,
            connect_args={
                "check_same_thread": False,
                "timeout": busy_timeout_ms / 1000.0,
                **connect_args,
            },
        )

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record) -> None:
            cursor = dbapi_conn.cursor()
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.close()

        return engine
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    return create_engine(url, pool_pre_ping=True, connect_args=connect_args)


def get_engine(settings: Settings) -> Engine:
    """The process-wide engine for this URL (created on first use)."""
    key = (settings.sqlalchemy_url, settings.sqlite_busy_timeout_ms)
    with _engines_lock:
        engine = _engines.get(key)
        if engine is None:
            engine = _engines[key] = make_engine(settings)
        return engine


def dispose_engines() -> None:
    """Close every cached engine (tests; after a fork)."""
    with _engines_lock:
        for engine in _engines.values():
            engine.dispose()
        _engines.clear()


@contextlib.contextmanager
def session_scope(engine: Engine) -> Iterator[Session]:
    """One transaction: commit when the block ends, roll back (and re-raise) on error."""
    session = Session(bind=engine, expire_on_commit=False)
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


#: SQLite result codes (the low byte of an extended code) that say the database's STORAGE
#: failed: SQLITE_READONLY, SQLITE_IOERR, SQLITE_FULL, SQLITE_CANTOPEN.
_SQLITE_STORAGE_CODES = frozenset({8, 10, 13, 14})
#: The same in SQLite's words, for a driver error that carries no code.
_SQLITE_STORAGE_MESSAGES = ("database or disk is full", "disk i/o error", "readonly database",
                            "unable to open database file")
#: PostgreSQL SQLSTATEs of the same kind: class 53 (insufficient resources: disk full, out of
#: memory), 58030 (I/O error), 25006 (read-only transaction: a standby, a read-only volume).
_PG_STORAGE_STATES = ("53", "58030", "25006")


def is_storage_failure(exc: BaseException) -> bool:
    """True when a database error says its storage failed (disk full, read-only, I/O
    error), not the statement: the same write can succeed once there is space again. Checks
    the driver's error under SQLAlchemy's wrapper (``exc.orig``)."""
    orig = getattr(exc, "orig", None) or exc
    code = getattr(orig, "sqlite_errorcode", None)
    if isinstance(code, int):
        return code & 0xFF in _SQLITE_STORAGE_CODES
    state = getattr(orig, "sqlstate", None) or getattr(orig, "pgcode", None)
    if isinstance(state, str):
        return state.startswith(_PG_STORAGE_STATES)
    if type(orig).__module__ == "sqlite3" or type(orig).__module__.startswith("sqlite3."):
        return any(m in str(orig).lower() for m in _SQLITE_STORAGE_MESSAGES)
    return False


def ping(engine: Engine) -> bool:
    """True when the database answers ``SELECT 1``."""
    try:
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        return True
    except Exception as exc:  # any driver error means "not reachable" here
        logger.warning("database ping failed: %s", exc)
        return False


def alembic_config(connection=None):
    from alembic.config import Config

    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    if connection is not None:
        config.attributes["connection"] = connection
    return config


def run_migrations(settings: Settings, engine: Engine | None = None) -> None:
    """``alembic upgrade head`` on the settings' database (or on ``engine``).

    Several processes (API, workers) may start at once: PostgreSQL serialises them with an
    advisory lock, SQLite with a lock file next to the database.
    """
    from alembic import command

    engine = engine or get_engine(settings)
    if is_sqlite(engine):
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        lock_path = settings.data_dir / ".migrations.lock"
        with open(lock_path, "a+") as lock_file:
            fcntl.flock(lock_file, fcntl.LOCK_EX)
            try:
                with engine.begin() as conn:
                    command.upgrade(alembic_config(conn), "head")
            finally:
                fcntl.flock(lock_file, fcntl.LOCK_UN)
    else:
        with engine.connect() as conn:
            conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": _PG_MIGRATION_LOCK_ID})
            conn.commit()
            try:
                with conn.begin():
                    command.upgrade(alembic_config(conn), "head")
            finally:
                conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": _PG_MIGRATION_LOCK_ID})
                conn.commit()
    logger.info("database schema is at head (%s)", engine.url.render_as_string(hide_password=True))
