"""Shared database fixtures: every test that asks for ``db_settings`` / ``db_engine`` runs once
on SQLite (a file in ``tmp_path``) and once on the PostgreSQL at ``PANOLOC_TEST_POSTGRES_URL``
(default ``postgresql+psycopg://postgres@127.0.0.1:5432/test``).

On PostgreSQL each test gets its own schema (``search_path`` set in the URL, so subprocess
workers use it too), dropped afterwards: parallel runs never see each other's rows. Where no
PostgreSQL answers, those cases are skipped with the reason shown.
"""

from __future__ import annotations

import functools
import io
import os
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import Engine, create_engine, text
from sqlalchemy.engine import make_url

from app.core.config import Settings
from app.core.db import make_engine, run_migrations, session_scope
from app.models import Panorama, PanoramaStatus

POSTGRES_URL = os.environ.get(
    "PANOLOC_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)

#: Small and fast: the fake backbone on 128 x 256 panoramas.
TEST_SETTINGS = {
    "backbone": "tiny-test",
    "pano_height_px": 128,
    "worker_poll_s": 0.05,
    "sqlite_busy_timeout_ms": 10_000,
}


@functools.cache
def postgres_unreachable_reason() -> str | None:
    """None when the test PostgreSQL answers, else why not (shown in the skip)."""
    try:
        engine = create_engine(POSTGRES_URL, connect_args={"connect_timeout": 3})
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        engine.dispose()
        return None
    except Exception as exc:  # driver missing, refused, auth: all mean "cannot test here"
        return f"PostgreSQL at {make_url(POSTGRES_URL).render_as_string()} not reachable: {exc}"


def make_test_settings(data_dir: Path, database_url: str | None = None, **overrides) -> Settings:
    return Settings(data_dir=data_dir, database_url=database_url, **{**TEST_SETTINGS, **overrides})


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
    schema = f"t_{uuid.uuid4().hex[:16]}"
    admin = create_engine(POSTGRES_URL)
    with admin.begin() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    url = make_url(POSTGRES_URL).update_query_dict({"options": f"-csearch_path={schema}"})
    try:
        yield url.render_as_string(hide_password=False)
    finally:
        with admin.begin() as conn:
            conn.execute(text(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE'))
        admin.dispose()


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


def synthetic_panorama(seed: int, height_px: int = 64) -> np.ndarray:
    """A smooth random 2:1 RGB panorama, distinct per seed (``height x 2*height x 3`` uint8)."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, size=(4, 16, 3)).astype(np.float32)
    rows = np.linspace(0, 3, height_px)
    cols = np.linspace(0, 16, 2 * height_px, endpoint=False)
    r0 = np.floor(rows).astype(int).clip(0, 2)
    c0 = np.floor(cols).astype(int) % 16
    fr = (rows - r0)[:, None, None]
    fc = (cols - np.floor(cols))[None, :, None]
    a = coarse[r0][:, c0]
    b = coarse[r0][:, (c0 + 1) % 16]
    c = coarse[r0 + 1][:, c0]
    d = coarse[r0 + 1][:, (c0 + 1) % 16]
    img = (1 - fr) * ((1 - fc) * a + fc * b) + fr * ((1 - fc) * c + fc * d)
    noise = rng.normal(0, 8, size=img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def png_bytes(rgb: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    return buf.getvalue()


def insert_panorama(settings: Settings, engine: Engine, image: bytes, lat: float = 0.0,
                    lon: float = 0.0, ext: str = "png", width_px: int = 128,
                    height_px: int = 64) -> int:
    """Store ``image`` and queue it as the upload endpoint does; returns the panorama id."""
    from app.storage import ImageStore

    sha256, relative = ImageStore(settings).save_stream(image, ext)
    with session_scope(engine) as session:
        row = Panorama(
            sha256=sha256, status=PanoramaStatus.QUEUED.value, lat=lat, lon=lon,
            image_path=relative, image_format=ext, width_px=width_px, height_px=height_px,
        )
        session.add(row)
        session.flush()
        return row.id


@pytest.fixture
def queue_panorama(db_settings, db_engine):
    """``queue_panorama(seed, lat=0, lon=0) -> id``: a synthetic panorama, stored and queued."""

    def _queue(seed: int, lat: float = 0.0, lon: float = 0.0) -> int:
        return insert_panorama(db_settings, db_engine, png_bytes(synthetic_panorama(seed)), lat, lon)

    return _queue
