"""The database's own panorama spacing, for the fusion stage's neighbour radius.

``app.vision.ranking.fusion.fusion_radius_from_positions`` turns the positions of the ready
panoramas (their median nearest-neighbour distance) into the radius within which two
panoramas count as captures of one place. That median is a slow statistic of the database: it is computed from every ready panorama's
position once, and again only when the number of ready panoramas has changed by more than
``RECOMPUTE_FRACTION`` (one ``count(*)`` per search otherwise; the computation itself takes
some 20-50 ms at 10k panoramas).
"""

from __future__ import annotations

import threading

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.models import Panorama, PanoramaStatus
from app.vision.ranking.fusion import fusion_radius_from_positions

#: Recompute when the ready count has moved by more than this fraction (or from < 2).
RECOMPUTE_FRACTION = 0.05

_lock = threading.Lock()
#: database URL -> (ready count when computed, radius in metres)
_cache: dict[str, tuple[int, float]] = {}


def _ready_count(session: Session) -> int:
    return int(session.scalar(
        select(func.count(Panorama.id)).where(Panorama.status == PanoramaStatus.READY.value)
    ) or 0)


def fusion_radius_m(session: Session) -> float:
    """The neighbour radius (metres) for the database behind ``session``."""
    key = str(session.get_bind().url)
    count = _ready_count(session)
    with _lock:
        cached = _cache.get(key)
    if cached is not None:
        n, radius = cached
        if min(n, count) >= 2 and abs(count - n) <= RECOMPUTE_FRACTION * n:
            return radius
        if n == count:
            return radius
    rows = session.execute(
        select(Panorama.lat, Panorama.lon).where(Panorama.status == PanoramaStatus.READY.value)
    ).all()
    radius = fusion_radius_from_positions([r.lat for r in rows], [r.lon for r in rows])
    with _lock:
        _cache[key] = (len(rows), radius)
    return radius
