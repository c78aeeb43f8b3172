"""ORM tables (SQLAlchemy 2, typed ``Mapped``). The schema itself is made only by Alembic
(``migrations/``); keep a migration in step with every change here.

Timestamps are UTC and timezone-aware in Python on every backend: `UTCDateTime` stores naive
UTC on SQLite (which has no time zones) and ``timestamptz`` on PostgreSQL.
"""

from __future__ import annotations

import datetime as dt
import enum

from sqlalchemy import (
    Date,
    DateTime,
    Float,
    Index,
    Integer,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class UTCDateTime(TypeDecorator):
    """A timezone-aware UTC datetime on every backend (naive input is taken as UTC)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            value = value.replace(tzinfo=dt.UTC)
        value = value.astimezone(dt.UTC)
        # SQLite stores text without an offset: store UTC wall time so strings compare in order.
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: dt.datetime | None, dialect) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=dt.UTC)
        return value.astimezone(dt.UTC)


class Base(DeclarativeBase):
    pass


class PanoramaStatus(str, enum.Enum):
    """Life cycle of a panorama: queued -> processing -> ready | failed (retries go back to
    queued)."""

    QUEUED = "queued"
    PROCESSING = "processing"
    READY = "ready"
    FAILED = "failed"


class Panorama(Base):
    """One uploaded equirectangular panorama and the state of its descriptor extraction."""

    __tablename__ = "panoramas"
    __table_args__ = (
        Index("ix_panoramas_status", "status"),
        UniqueConstraint("sha256", name="uq_panoramas_sha256"),
        # Ids are never reused (SQLite AUTOINCREMENT): descriptor files and index entries are
        # keyed by id, so a deleted panorama's id must not come back as another one.
        {"sqlite_autoincrement": True},
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    #: SHA-256 (hex) of the original upload: the same image uploaded twice is one panorama.
    sha256: Mapped[str] = mapped_column(String(64), nullable=False)
    status: Mapped[str] = mapped_column(
        String(16), nullable=False, default=PanoramaStatus.QUEUED.value
    )
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    #: How many times a worker claimed it (a retry or a re-claim after a dead worker counts).
    attempts: Mapped[int] = mapped_column(Integer, nullable=False, default=0)

    lat: Mapped[float] = mapped_column(Float, nullable=False)
    lon: Mapped[float] = mapped_column(Float, nullable=False)
    #: Compass heading of the panorama's centre column (degrees, 0 = north, clockwise).
    heading_deg: Mapped[float | None] = mapped_column(Float, nullable=True)
    #: Day of capture (a datetime is truncated to its date).
    captured_at: Mapped[dt.date | None] = mapped_column(Date, nullable=True)
    external_id: Mapped[str | None] = mapped_column(String(255), nullable=True, index=True)

    #: Original image, relative to ``Settings.data_dir`` (``images/<sha[:2]>/<sha>.<ext>``).
    image_path: Mapped[str] = mapped_column(String(512), nullable=False)
    image_format: Mapped[str] = mapped_column(String(16), nullable=False)
    width_px: Mapped[int] = mapped_column(Integer, nullable=False)
    height_px: Mapped[int] = mapped_column(Integer, nullable=False)

    #: The worker holding the job and until when (renewed while it works).
    lease_owner: Mapped[str | None] = mapped_column(String(128), nullable=True)
    lease_expires_at: Mapped[dt.datetime | None] = mapped_column(UTCDateTime, nullable=True)

    #: Descriptor file relative to ``data_dir`` and the hash of the model that made it.
    descriptor_path: Mapped[str | None] = mapped_column(String(512), nullable=True)
    model_fingerprint: Mapped[str | None] = mapped_column(String(64), nullable=True)

    created_at: Mapped[dt.datetime] = mapped_column(UTCDateTime, nullable=False, default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(
        UTCDateTime, nullable=False, default=utcnow, onupdate=utcnow
    )

    def __repr__(self) -> str:
        return f"Panorama(id={self.id!r}, status={self.status!r}, sha256={self.sha256[:12]!r}...)"
