"""Migrations, the Panorama table and the engine settings, on SQLite and PostgreSQL."""

from __future__ import annotations

import datetime as dt

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect, select, text
from sqlalchemy.exc import IntegrityError

from app.core.db import get_engine, make_engine, ping, run_migrations, session_scope
from app.models import Base, Panorama, PanoramaStatus
from tests.support import make_test_settings


def _row(sha: str = "a" * 64, **kw) -> Panorama:
    return Panorama(sha256=sha, lat=47.5, lon=8.5, image_path="images/aa/x.png",
                    image_format="png", width_px=128, height_px=64, **kw)


def test_migrations_create_the_schema_exactly_as_the_models_say(db_settings, db_engine):
    inspector = inspect(db_engine)
    assert "panoramas" in inspector.get_table_names()
    assert {ix["name"] for ix in inspector.get_indexes("panoramas")} >= {
        "ix_panoramas_status", "ix_panoramas_external_id"
    }
    with db_engine.connect() as conn:
        assert compare_metadata(MigrationContext.configure(conn), Base.metadata) == []
        version = conn.execute(text("SELECT version_num FROM alembic_version")).scalar()
    assert version == "0001"
    run_migrations(db_settings, db_engine)  # idempotent


def test_defaults_timestamps_are_utc_aware_and_sha_is_unique(db_engine):
    with session_scope(db_engine) as session:
        session.add(_row(heading_deg=12.5, captured_at=dt.date(2021, 5, 3), external_id="cam-1"))
    with session_scope(db_engine) as session:
        row = session.scalars(select(Panorama)).one()
        assert row.status == PanoramaStatus.QUEUED.value == "queued"
        assert row.attempts == 0
        assert row.captured_at == dt.date(2021, 5, 3)
        assert row.created_at.tzinfo is not None
        assert row.created_at.utcoffset() == dt.timedelta(0)
        assert abs(row.created_at - dt.datetime.now(dt.UTC)) < dt.timedelta(minutes=1)
        first_updated = row.updated_at
        row.status = PanoramaStatus.READY.value
    with session_scope(db_engine) as session:
        assert session.scalars(select(Panorama)).one().updated_at >= first_updated
    with pytest.raises(IntegrityError):
        with session_scope(db_engine) as session:
            session.add(_row())


def test_aware_non_utc_datetimes_are_stored_as_the_same_instant(db_engine):
    cest = dt.timezone(dt.timedelta(hours=2))
    when = dt.datetime(2024, 6, 1, 14, 0, tzinfo=cest)
    with session_scope(db_engine) as session:
        session.add(_row(lease_expires_at=when))
    with session_scope(db_engine) as session:
        stored = session.scalars(select(Panorama.lease_expires_at)).one()
    assert stored == when and stored.utcoffset() == dt.timedelta(0)


def test_session_scope_rolls_back_on_error(db_engine):
    with pytest.raises(RuntimeError):
        with session_scope(db_engine) as session:
            session.add(_row())
            session.flush()
            raise RuntimeError("boom")
    with session_scope(db_engine) as session:
        assert session.scalars(select(Panorama)).all() == []


def test_sqlite_engine_uses_wal_busy_timeout_and_foreign_keys(tmp_path):
    settings = make_test_settings(tmp_path / "nested" / "data", sqlite_busy_timeout_ms=1234)
    engine = make_engine(settings)
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() == 1234
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    assert (tmp_path / "nested" / "data").is_dir()
    assert ping(engine)
    assert get_engine(settings) is get_engine(settings)
    engine.dispose()


def test_ping_is_false_when_the_database_is_unreachable(tmp_path):
    settings = make_test_settings(
        tmp_path, "postgresql+psycopg://nobody@127.0.0.1:1/none?connect_timeout=1"
    )
    assert ping(make_engine(settings)) is False


def test_concurrent_migrations_are_serialised(db_url, tmp_path):
    """API and workers start together: each runs the migrations; none may fail."""
    import threading

    settings = make_test_settings(tmp_path / "concurrent", db_url)
    errors: list[BaseException] = []

    def migrate() -> None:
        engine = make_engine(settings)
        try:
            run_migrations(settings, engine)
        except BaseException as exc:  # collected and asserted below
            errors.append(exc)
        finally:
            engine.dispose()

    threads = [threading.Thread(target=migrate) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert errors == []
    engine = make_engine(settings)
    assert "panoramas" in inspect(engine).get_table_names()
    engine.dispose()
