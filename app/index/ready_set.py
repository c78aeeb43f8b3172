"""What the DB says the index should hold: the ready panoramas and the model that described
each. Read with two queries: a cheap aggregate (`summary`) polled by `PanoramaIndex.sync`, and
the id list (`ready_fingerprints`) only when the aggregate changed."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy import Engine, func, select

from app.core.config import Settings
from app.core.db import get_engine
from app.models import Panorama, PanoramaStatus


@dataclass(frozen=True)
class ReadySummary:
    """Cheap fingerprint of the ready set: changes whenever a panorama becomes ready, stops
    being ready, or a ready row is touched."""

    count: int
    max_updated_at: Any
    id_sum: int


def summary(engine: Engine) -> ReadySummary:
    with engine.connect() as conn:
        row = conn.execute(
            select(
                func.count(Panorama.id),
                func.max(Panorama.updated_at),
                func.coalesce(func.sum(Panorama.id), 0),
            ).where(Panorama.status == PanoramaStatus.READY.value)
        ).one()
    return ReadySummary(int(row[0]), row[1], int(row[2]))


def ready_fingerprints(engine: Engine) -> dict[int, str | None]:
    """Ready panorama id -> the fingerprint hash of the model that made its descriptors."""
    with engine.connect() as conn:
        rows = conn.execute(
            select(Panorama.id, Panorama.model_fingerprint).where(
                Panorama.status == PanoramaStatus.READY.value
            )
        ).all()
    return {int(pid): fp for pid, fp in rows}


def split_by_model(ready: dict[int, str | None], fingerprint_hash: str) -> tuple[list[int], list[int]]:
    """``(usable, stale)`` sorted ids: described by the model ``fingerprint_hash``, or not."""
    usable = sorted(pid for pid, fp in ready.items() if fp == fingerprint_hash)
    stale = sorted(pid for pid, fp in ready.items() if fp != fingerprint_hash)
    return usable, stale


def positions(engine: Engine, ids: list[int]) -> dict[int, tuple[float, float]]:
    """Panorama id -> ``(lat_deg, lon_deg)`` of those of ``ids`` that have a row."""
    found: dict[int, tuple[float, float]] = {}
    with engine.connect() as conn:
        for lo in range(0, len(ids), 1000):  # bounded IN lists
            rows = conn.execute(
                select(Panorama.id, Panorama.lat, Panorama.lon).where(Panorama.id.in_(ids[lo:lo + 1000]))
            ).all()
            found.update({int(pid): (float(lat), float(lon)) for pid, lat, lon in rows})
    return found


class DbCatalog:
    """What a backend that stores positions asks the DB (`milvus.backend.Catalog`): the
    positions of panoramas being indexed and the ready set, through the process's engine of
    ``settings`` (`app.core.db.get_engine`)."""

    def __init__(self, settings: Settings):
        self.settings = settings

    def _engine(self) -> Engine:
        return get_engine(self.settings)

    def positions(self, ids: list[int]) -> dict[int, tuple[float, float]]:
        return positions(self._engine(), ids)

    def ready_ids(self) -> set[int]:
        return set(ready_fingerprints(self._engine()))
