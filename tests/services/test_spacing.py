"""``app.services.spacing``: the fusion radius from the database's own spacing, cached."""

from __future__ import annotations

import numpy as np
import pytest

from app.common.geo import EARTH_RADIUS_M
from app.core.db import session_scope
from app.models import Panorama, PanoramaStatus
from app.services import spacing


def _add(engine, n: int, start: int, step_m: float, status: str = PanoramaStatus.READY.value) -> None:
    step_deg = np.degrees(step_m / EARTH_RADIUS_M)
    with session_scope(engine) as session:
        for i in range(start, start + n):
            session.add(Panorama(sha256=f"{i:064x}", status=status, lat=47.0 + step_deg * i,
                                 lon=8.0, image_path=f"images/{i}.png", image_format="png",
                                 width_px=128, height_px=64))


def test_radius_is_twice_the_spacing_and_recomputed_only_on_real_change(db_engine, monkeypatch):
    monkeypatch.setattr(spacing, "_cache", {})
    calls = []
    real = spacing.fusion_radius_from_positions
    monkeypatch.setattr(spacing, "fusion_radius_from_positions",
                        lambda *a, **k: calls.append(1) or real(*a, **k))
    with session_scope(db_engine) as session:
        assert spacing.fusion_radius_m(session) == 40.0  # empty: no spacing, the maximum
    _add(db_engine, 40, 0, step_m=10.0)
    _add(db_engine, 5, 1000, step_m=1.0, status=PanoramaStatus.QUEUED.value)  # not ready
    with session_scope(db_engine) as session:
        assert spacing.fusion_radius_m(session) == pytest.approx(20.0)  # 10 m apart
        assert spacing.fusion_radius_m(session) == pytest.approx(20.0)
    assert len(calls) == 2  # the empty database, then 40 ready ones; the repeat was cached
    _add(db_engine, 1, 40, step_m=10.0)  # +2.5 %: the spacing is a slow statistic
    with session_scope(db_engine) as session:
        assert spacing.fusion_radius_m(session) == pytest.approx(20.0)
    assert len(calls) == 2
    _add(db_engine, 20, 100, step_m=1.0)  # +49 %, 1 m apart: recomputed
    with session_scope(db_engine) as session:
        assert spacing.fusion_radius_m(session) == pytest.approx(20.0)  # median still 10 m (41 of 61)
    assert len(calls) == 3
