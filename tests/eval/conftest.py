"""Fixtures of the evaluation tests: ``world``, a small ingested database for the
self-evaluation (tiny-test backbone, synthetic panoramas laid out as ``LAYOUT``)."""

from __future__ import annotations

import datetime as dt
import math

import pytest
from sqlalchemy.orm import Session

from app.common.geo import EARTH_RADIUS_M
from app.core.db import dispose_engines, make_engine, run_migrations
from app.index import PanoramaIndex
from app.models import Panorama
from app.services.model import VisionModel
from tests.support import (
    PANO_HEIGHT_PX,
    insert_panorama,
    make_test_settings,
    run_worker_until_idle,
)
from tests.support.images import encode, synthetic_panorama

LAT, LON = 47.0, 8.0
D1, D2 = dt.date(2020, 1, 1), dt.date(2021, 6, 1)


def _east(metres: float, lat: float = LAT, lon: float = LON) -> float:
    return lon + math.degrees(metres / (EARTH_RADIUS_M * math.cos(math.radians(lat))))


def _north(metres: float, lat: float = LAT) -> float:
    return lat + math.degrees(metres / EARTH_RADIUS_M)


#: (lat, lon, captured_at) of panoramas 1..7 (ids in insertion order).
LAYOUT = [
    (LAT, LON, D1),                  # 1
    (LAT, _east(10), D2),            # 2: another date, 10 m from 1
    (_north(5), LON, D1),            # 3: same date as 1, 5 m
    (LAT, _east(1), D2),             # 4: 1 m from 1: merged with it
    (48.0, 9.0, None),               # 5: no date
    (_north(8, 48.0), 9.0, D1),      # 6: 8 m from 5
    (49.0, 10.0, D1),                # 7: alone
]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    settings = make_test_settings(tmp_path_factory.mktemp("selfeval") / "data")
    engine = make_engine(settings)
    run_migrations(settings, engine)
    ids = [insert_panorama(settings, engine, encode(synthetic_panorama(40 + i)), lat, lon, "jpg",
                           2 * PANO_HEIGHT_PX, PANO_HEIGHT_PX)
           for i, (lat, lon, _) in enumerate(LAYOUT)]
    with Session(engine) as session:
        for pid, (_, _, day) in zip(ids, LAYOUT):
            session.get(Panorama, pid).captured_at = day
        session.commit()
    model = VisionModel.from_settings(settings)
    assert run_worker_until_idle(settings, engine=engine, model=model) == len(LAYOUT)
    index = PanoramaIndex(settings, model.fingerprint_hash)
    index.rebuild(engine)
    assert index.n_panoramas == len(LAYOUT)
    yield settings, engine, model, index, ids
    engine.dispose()
    dispose_engines()
